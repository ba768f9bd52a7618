"""``cilqg validate ... --estimator is``: the pilot, the proposal it fits, and the proposal's file.

An importance-sampled campaign (`montecarlo.results.rare`) runs, for each method:

1. a *pilot* of ``--pilot N`` crude episodes (indices `PILOT_FIRST_INDEX` ``..``, never a
   campaign's, so the proposal is independent of the episodes it weighs), in this process;
2. `montecarlo.runs.rare.proposal_from_pilot` on the pilot's normals and margins, each step's
   margins fitted on its `causal_columns`: a defensive mixture aimed at the `AIMED_PAIRS` most
   probable (step, constraint) pairs, unshifted weight `ALPHA0`;
3. the campaign's episodes, weighted, through the normal machinery (`montecarlo.runs.campaign`):
   episode ``i`` is keyed by ``(seed, i, proposal)``, so results do not depend on ``--jobs``.

The proposal is saved in the run directory as ``proposal-<method>.json`` (`proposal_path`,
written atomically) and its sha256 in the run's metadata (``estimator``, `meta_value`), so that a
``--resume`` weighs its new episodes with exactly the same proposal; the metadata also keeps what
the summaries show of it (`SHOWN`), so they read the store alone.  A crude campaign writes
neither (its store is the one it always was); a store without ``estimator`` is a crude one.
"""
import hashlib
import json
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import UsageError
from ..files import atomic_write
from ..names import state_constraint_names
from ..results.rare import MixtureProposal
from .rare import causal_columns, crude_proposal, noise_dim, noise_layout, proposal_from_pilot, run_weighted
from .rundir import safe_component

__all__ = ["ESTIMATORS", "PILOT_FIRST_INDEX", "MIN_PILOT", "AIMED_PAIRS", "ALPHA0", "Aim", "default_pilot",
           "check_estimator_name", "check_estimator", "prepare_aims", "save_aims", "meta_value", "proposal_path",
           "read_proposal", "scenario_sha256"]

ESTIMATORS = ("crude", "is")
#: The pilot's first episode index: above every campaign index (``--episodes`` is at most 10**6).
PILOT_FIRST_INDEX = 10**6
MIN_PILOT = 20
AIMED_PAIRS = 8
ALPHA0 = 0.1
_FORMAT = 1
#: The proposal's fields kept in the run's metadata too (`meta_value`).
SHOWN = ("components", "alpha0", "aimed", "left_out", "pilot")


def default_pilot(scenario):
    """Pilot episodes by default: twice (the noise dimension ``d`` + 1), so that even the last
    step's margins (fitted on up to ``d`` coordinates) get a plain least-squares fit with as many
    residual degrees of freedom as coefficients."""
    return 2 * (noise_dim(noise_layout(scenario)) + 1)


def _stored_spec(stored):
    """The stored ``estimator`` entry of a run's metadata; a store without one is a crude run."""
    return dict((stored or {}).get("estimator") or {"name": "crude"})


def check_estimator_name(estimator):
    """A `UsageError` naming ``--estimator`` unless it is None or one of `ESTIMATORS`."""
    if estimator is not None and estimator not in ESTIMATORS:
        raise UsageError(f"--estimator: expected one of {', '.join(ESTIMATORS)}, got {estimator!r}")


def check_estimator(estimator, pilot, stored, run_dir, scenario):
    """``{"name", "pilot"}`` of ``--estimator``/``--pilot`` (``stored``: the resumed run's metadata,
    None for a new run); every inconsistency is a `UsageError` naming the flag."""
    check_estimator_name(estimator)
    if pilot is not None:
        if isinstance(pilot, bool) or not isinstance(pilot, (int, np.integer)):
            raise UsageError(f"--pilot: expected an integer, got {pilot!r}")
        if pilot < MIN_PILOT:
            raise UsageError(f"--pilot must be >= {MIN_PILOT}, got {pilot}")
    if stored is not None:
        spec = _stored_spec(stored)
        if estimator is not None and estimator != spec["name"]:
            raise UsageError(f"--estimator {estimator}: the campaign in {str(run_dir)!r} was run with --estimator "
                             f"{spec['name']}; resume it with the same estimator")
        estimator = spec["name"]
        if pilot is not None and pilot != spec.get("pilot"):
            raise UsageError(f"--pilot {pilot}: the campaign in {str(run_dir)!r} fitted its proposal on a pilot of "
                             f"{spec.get('pilot')} episodes; resume it without --pilot")
        pilot = spec.get("pilot")
    estimator = estimator or "crude"
    if pilot is not None and estimator != "is":
        raise UsageError("--pilot needs --estimator is")
    if estimator == "is" and not state_constraint_names(scenario):
        raise UsageError(f"--estimator is: scenario {scenario.name!r} has no obstacle, so no state constraint whose "
                         "violations to aim at; run it crude (without --estimator)")
    if estimator == "is" and pilot is None:
        pilot = default_pilot(scenario)
    return {"name": estimator, "pilot": None if estimator == "crude" else int(pilot)}


@dataclass
class Aim:
    """One method's proposal: the mixture, its JSON record, the record's text (what is saved)
    and whether it is new (fitted by this run, not yet saved)."""

    proposal: MixtureProposal
    record: dict
    text: str
    new: bool

    @property
    def sha256(self):
        return hashlib.sha256(self.text.encode("utf-8")).hexdigest()


def scenario_sha256(scenario):
    """The sha256 of the scenario's text, as a campaign stores it (``scenario_sha256``)."""
    return hashlib.sha256(scenario.text.encode("utf-8")).hexdigest()


def proposal_path(run_dir, method):
    """``run_dir/proposal-<method>.json``."""
    return Path(run_dir) / f"proposal-{safe_component(method)}.json"


def read_proposal(path, scenario, method, flag="--proposal", seed=None, episode=None):
    """The `Aim` saved at ``path`` (a ``proposal-<method>.json`` of an ``--estimator is`` run), checked
    against ``method`` (the proposal was fitted on that method's pilot), ``scenario`` (its text's
    sha256, where the file records it, and its noise layout), the campaign's ``seed`` and an
    ``episode`` index it drew (not a pilot's: those are crude); an unreadable, malformed or
    mismatched file is a `UsageError` naming ``flag``."""
    try:
        aim = _aim_from_text(Path(path).read_text(encoding="utf-8"), new=False)
        fitted_for = aim.record["method"]
    except OSError as exc:
        raise UsageError(f"{flag} {str(path)!r}: cannot read it ({exc.strerror or exc})") from None
    except (ValueError, KeyError, TypeError) as exc:
        raise UsageError(f"{flag} {str(path)!r}: not a saved importance-sampling proposal ({exc})") from None
    if fitted_for != method:
        raise UsageError(f"{flag} {str(path)!r}: a proposal for {fitted_for}, not {method}")
    fitted_on, sha = aim.record.get("scenario_sha256"), scenario_sha256(scenario)
    if fitted_on is not None and fitted_on != sha:
        raise UsageError(f"{flag} {str(path)!r}: fitted on scenario {aim.record.get('scenario_name')!r} "
                         f"(sha256 {fitted_on[:12]}...), not on this {scenario.name!r} (sha256 {sha[:12]}...)")
    pilot_seed = (aim.record.get("pilot") or {}).get("seed")
    if seed is not None and pilot_seed is not None and int(pilot_seed) != int(seed):
        raise UsageError(f"{flag} {str(path)!r}: the proposal of a campaign of --seed {pilot_seed}, not {seed}")
    if episode is not None and episode >= PILOT_FIRST_INDEX:
        raise UsageError(f"{flag}: episode {episode} is a pilot's (from {PILOT_FIRST_INDEX:,}), drawn crude; "
                         "record it without --proposal")
    d = noise_dim(noise_layout(scenario))
    if aim.proposal.shifts.ndim != 2 or aim.proposal.shifts.shape[1] != d:
        raise UsageError(f"{flag} {str(path)!r}: its shifts are for {aim.proposal.shifts.shape[-1]} noise inputs, "
                         f"scenario {scenario.name!r} draws {d}")
    return aim


def _aim_from_text(text, new):
    rec = json.loads(text)
    proposal = MixtureProposal(shifts=np.array(rec["shifts"], float), alphas=np.array(rec["alphas"], float))
    return Aim(proposal, rec, text, new)


def _fit(scenario, method, seed, pilot):
    """Run ``pilot`` crude episodes of ``method`` and fit its proposal; a pilot that reaches no pair
    often enough is a `UsageError` naming ``--pilot``."""
    out = run_weighted(scenario, method, crude_proposal(scenario), pilot, seed, first_index=PILOT_FIRST_INDEX,
                       pilot=True)
    if out["episodes"] == 0:
        raise UsageError(f"--pilot {pilot}: every pilot episode of {method} failed; no proposal can be fitted")
    try:
        proposal, aimed, left_out = proposal_from_pilot(out["xi"], out["margins"], pairs=AIMED_PAIRS, alpha0=ALPHA0,
                                                        columns=causal_columns(scenario))
    except ValueError as exc:
        raise UsageError(f"--pilot {pilot}: {exc}; use a larger --pilot") from None
    names = state_constraint_names(scenario)
    rec = {"format": _FORMAT, "method": method, "scenario_name": scenario.name,
           "scenario_sha256": scenario_sha256(scenario), "alpha0": ALPHA0, "components": len(aimed),
           "aimed": [[int(k), names[i], float(p)] for k, i, p in aimed], "left_out": left_out,
           "pilot": {"episodes": int(pilot), "first_index": PILOT_FIRST_INDEX, "failed": out["failed_episodes"],
                     "seed": int(seed)},
           "alphas": proposal.alphas.tolist(), "shifts": proposal.shifts.tolist()}
    return _aim_from_text(json.dumps(rec), new=True)


def prepare_aims(spec, scenario, methods, seed, run_dir, stored, announce=True):
    """``{method: Aim}`` of an ``is`` campaign (``{}`` for a crude one): on resume the saved proposal
    (checked against the sha256 in the metadata), else fitted on a fresh pilot.  Writes nothing."""
    if spec["name"] != "is":
        return {}
    saved = _stored_spec(stored).get("proposals") or {}
    d = noise_dim(noise_layout(scenario))
    if announce and spec["pilot"] <= d and any(m not in saved for m in methods):
        print(f"--pilot {spec['pilot']} is not more than the {d} noise inputs of an episode: the margins of the "
              "later steps are fitted by ridge regression, which aims their shifts off target (default --pilot "
              f"{default_pilot(scenario)})", file=sys.stderr)
    aims = {}
    for m in methods:
        path = proposal_path(run_dir, m)
        if m in saved:
            try:
                text = path.read_text(encoding="utf-8")
            except OSError as exc:
                raise UsageError(f"--resume: cannot read the proposal {str(path)!r}: {exc.strerror or exc}") from None
            aims[m] = _aim_from_text(text, new=False)
            want = saved[m].get("sha256", "")
            if aims[m].sha256 != want:
                raise UsageError(f"--resume: the proposal {str(path)!r} is not the one the campaign stored "
                                 f"(sha256 {aims[m].sha256[:12]} vs {want[:12]})")
            continue
        if announce:
            print(f"validate {scenario.name}: pilot of {spec['pilot']} crude episodes of {m} to fit the "
                  "importance-sampling proposal", file=sys.stderr)
        try:
            aims[m] = _fit(scenario, m, seed, spec["pilot"])
        except KeyboardInterrupt as exc:   # nothing is stored before every pilot has ended
            print(f"campaign interrupted in the pilot of {m}: this run stored nothing (its episodes begin once its "
                  "pilots have fitted their proposals); run the command again", file=sys.stderr)
            exc.resume_hint_printed = True
            raise
    return aims


def save_aims(run_dir, aims):
    """Write every new proposal of ``aims`` to its `proposal_path`, atomically."""
    for m, aim in aims.items():
        if aim.new:
            with atomic_write(proposal_path(run_dir, m), "w", encoding="utf-8") as fh:
                fh.write(aim.text)
            aim.new = False


def meta_value(spec, aims, stored):
    """The run's ``estimator`` metadata: the spec and, per method, its proposal's sha256 and what the
    summaries and the report show of it (`SHOWN`: everything but the shifts and weights)."""
    proposals = dict(_stored_spec(stored).get("proposals") or {})
    proposals.update({m: {"sha256": aim.sha256, **{key: aim.record[key] for key in SHOWN}} for m, aim in aims.items()})
    return {"name": spec["name"], "pilot": spec["pilot"], "proposals": proposals}
