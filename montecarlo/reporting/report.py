"""``cilqg report DIR [--format md|html]``: the validation report of a campaign, from its store alone.

Nothing is re-simulated: every number and plot comes from the SQLite store of the run directory
(read through `montecarlo.reporting.data`).  The report is ``DIR/report.md`` (or ``DIR/report.html``,
self-contained apart from the PNGs, which it references relatively) and its plots are
``DIR/report/*.png`` (``DIR/report-html/*.png`` for the html one, so that either can be written
without breaking the other's pictures).

Sections (`SECTIONS`; one row / panel per method in each), verdicts first:

1. Verdicts and violation rate per step: the numbers ``cilqg validate --json`` prints (the same
   summaries on the same arrays, `montecarlo.reporting.data`), so both always agree, with the
   stopping rule behind each verdict (fixed n: Clopper-Pearson, Šidák-corrected, interval
   ``exact``; until settled: anytime-valid, the episode it was decided at or "not settled at N",
   the under-sampled pairs), and the key plot (``violation_rate.png``): the rate per step, max over
   constraints, its two-sided 95% Clopper-Pearson interval, its Šidák-corrected one-sided upper
   bound and the target ``1 - p``.
2. Sequential test (``sequential_test.png``, until-settled campaigns only; one line otherwise):
   per look, the worst pair's rate with its confidence-sequence band and ``1 - p``; the worst
   ``log M+`` and the smallest ``log M-`` against the threshold ``log(m/alpha)``; the decision.
3. Trajectory fan (``trajectory_fan.png``): true paths over the obstacles, violators in red.
4. NEES per step (``nees.png``) against the chi-square (4 dof) 95% band of the mean.
5. Solve time (``solve_time.png``): histogram, percentiles, the paper's Table I value.
6. Iterations per replan (``iterations.png``): inner and outer iterations, planner status.
7. Calibration (``calibration.png``): the plan's one-step-ahead position prediction
   ``N(pred_mean_k, pred_cov_k)`` (made at step ``k-1``) against the true position at ``k``:
   ``d2 = r^T P^-1 r`` with ``r = true_xy_k - pred_mean_k`` is chi-square with 2 dof (mean 2) if
   the prediction is calibrated; plus the empirical / predicted variance along and across the
   heading, and the violations of each static obstacle's margin the plans expected against those
   observed (`derived.predicted_risk`), also by the status of the replan that led to each step
   (`derived.risk_by_replan`; ``violations_by_replan.png``: the violated steps per step, stacked by
   that status).
8. Worst episodes (``worst_margins.png``): the episodes with the largest state margin (positive =
   violated, metres), and the Rerun viewer's picture of their recordings when the episode was
   recorded and a headless screenshot can be taken (`montecarlo.recording.viewer.screenshot`).
9. Run parameters: everything needed to reproduce the campaign (scenario, its sha256, seed,
   package version, episodes, stopping rule, p, horizon, dt, machine, creation time, command
   line), and the stored scenario text, folded away.

Modules: `data` (reading), `derived` (calibration, extremes, per-step bands, the sequential test's
looks), `plots`, `fan` and `sequential_plot` (the PNGs), `document` (the Markdown/HTML model),
`sections` (the text), this one (assembly).

Atomicity: the plots go to a temporary folder and the document to a temporary file in ``DIR``
(`montecarlo.files.atomic_write`); both are renamed into place only once everything is written.  A
missing or invalid ``DIR``, one without a store, or one the report cannot write into is a
`montecarlo.errors.UsageError` and nothing is written.
"""
import datetime as _dt
import os
import shutil
from pathlib import Path

from ..errors import UsageError
from ..files import atomic_write
from ..recording.viewer import ScreenshotUnavailable, screenshot
from .data import constraint_names, load_campaign, sequential_state, stored_scenario
from .importance import section_importance
from .derived import calibration, predicted_risk, risk_by_replan, sequential_track, worst_episodes
from .document import Doc
from .fan import plot_fan
from .paper import PAPER_TABLE_I
from .plots import (plot_by_replan, plot_calibration, plot_iterations, plot_nees, plot_solve, plot_violation,
                    plot_worst)
from .sections import (SECTIONS, section_calibration, section_fan, section_iterations, section_nees,
                       section_params, section_sequential, section_solve, section_verdicts, section_worst,
                       summary_line)
from .sequential_plot import plot_sequential

__all__ = ["write_report", "build", "PLOT_FILES", "SEQUENTIAL_PLOT_FILES", "REPORT_DIRNAME", "PLOT_DIRNAMES",
           "SECTIONS", "FORMATS"]

REPORT_DIRNAME = "report"
#: the plots' folder of each format's document: each has its own, so that writing one never removes
#: a picture the other links
PLOT_DIRNAMES = {"md": REPORT_DIRNAME, "html": f"{REPORT_DIRNAME}-html"}
FORMATS = ("md", "html")
SCREENSHOTS_PER_METHOD = 1   # viewer pictures per method (each takes seconds)

PLOT_FILES = {
    "violation": "violation_rate.png",
    "fan": "trajectory_fan.png",
    "nees": "nees.png",
    "solve": "solve_time.png",
    "iterations": "iterations.png",
    "calibration": "calibration.png",
    "by_replan": "violations_by_replan.png",
    "worst": "worst_margins.png",
}
#: The plots written only for an until-settled campaign.
SEQUENTIAL_PLOT_FILES = {"sequential": "sequential_test.png"}


# ============================================================================ assembly
def _screenshots(run_dir, meta, data, worst, tmp_dir, enabled, timeout, dirname=REPORT_DIRNAME):
    """Per method: ``[("png", idx, relpath, where) | ("text", idx, line)]`` for the worst recorded episodes,
    each picture taken at the episode's worst step and framed on the vehicle and that constraint."""
    out = {}
    for md in data:
        rowmap = {int(r["idx"]): r for r in md.rows}
        items = []
        names = constraint_names(meta, md.margins.shape[2])
        for e, value, step, cons in worst[md.name]:
            idx = int(md.a["index"][e])
            r = rowmap.get(idx, {})
            if not r.get("rrd") or len(items) >= SCREENSHOTS_PER_METHOD:
                continue
            rrd = Path(run_dir) / r["rrd"]
            mcap = (Path(run_dir) / r["mcap"]) if r.get("mcap") else None
            where = f"`{rrd}`" + (f", `{mcap}`" if mcap else "")
            if not enabled:
                items.append(("text", idx, f"Screenshot of `{md.name}` episode {idx} not taken (--no-screenshots); "
                                           f"recordings: {where}."))
                continue
            name = f"worst_{md.name}-{idx}.png"
            try:
                screenshot(rrd, Path(tmp_dir) / name, timeout=timeout, step=step,
                           constraint=names[cons] if cons >= 0 else None)
                at = f"step k = {step}" + (f", {names[cons]}" if cons >= 0 else "") + f": margin {value:+.3f} m"
                items.append(("png", idx, f"{dirname}/{name}", at))
            except ScreenshotUnavailable as exc:
                items.append(("text", idx, f"Screenshot of `{md.name}` episode {idx} unavailable ({exc}); "
                                           f"recordings: {where}."))
            except Exception as exc:  # never fail the report over a picture
                items.append(("text", idx, f"Screenshot of `{md.name}` episode {idx} failed "
                                           f"({type(exc).__name__}: {exc}); recordings: {where}."))
        out[md.name] = items
    return out


def build(run_dir, store_file, meta, data, out_dir, screenshots=True, screenshot_timeout=60.0, dirname=REPORT_DIRNAME):
    """Write every plot into ``out_dir`` and return the `Doc` (image paths relative to ``run_dir``, in its
    folder ``dirname``, where ``out_dir`` will be)."""
    p = float(meta["p"])
    dt = float(meta.get("dt") or 1.0)
    scenario = stored_scenario(meta)
    files = {key: Path(out_dir) / name for key, name in {**PLOT_FILES, **SEQUENTIAL_PLOT_FILES}.items()}
    state = sequential_state(meta)
    seq = [md for md in data if md.seq is not None]
    tracks = {md.name: sequential_track(md, state, constraint_names(meta, md.a["state_viol"].shape[2]))
              for md in seq}
    cals = {md.name: calibration(md.a) for md in data}
    risks = {md.name: predicted_risk(md.a, scenario.obstacles) if scenario is not None else {} for md in data}
    by_replan = {md.name: risk_by_replan(md.a, scenario.obstacles) if scenario is not None else {} for md in data}
    worst = {md.name: worst_episodes(md) for md in data}
    plot_violation(data, p, dt, files["violation"])
    if seq:
        plot_sequential(seq, tracks, state, p, files["sequential"])
    plot_fan(data, scenario, files["fan"], seed=int(meta.get("seed") or 0))
    plot_nees(data, dt, files["nees"])
    plot_solve(data, PAPER_TABLE_I.get(meta.get("scenario_name")), files["solve"])
    plot_iterations(data, files["iterations"])
    plot_calibration(data, cals, dt, p, files["calibration"])
    plot_by_replan(data, p, dt, files["by_replan"])
    plot_worst(data, worst, dt, files["worst"])
    shots = _screenshots(run_dir, meta, data, worst, out_dir, screenshots, screenshot_timeout, dirname)

    def rel(key):
        return f"{dirname}/{files[key].name}"

    doc = Doc()
    doc.h(1, f"Validation report: `{meta.get('scenario_name', '?')}`")
    now = _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")
    doc.p(summary_line(meta, data, store_file, now))
    section_verdicts(doc, meta, data, scenario, rel)
    section_importance(doc, data)
    section_sequential(doc, data, state, tracks, rel)
    section_fan(doc, data, scenario, rel)
    section_nees(doc, data, rel)
    section_solve(doc, meta, data, rel)
    section_iterations(doc, data, rel)
    section_calibration(doc, data, cals, p, rel, risks, constraint_names(meta, data[0].a["state_viol"].shape[2]),
                        by_replan)
    section_worst(doc, run_dir, meta, data, worst, shots, rel)
    section_params(doc, meta, data, store_file, run_dir)
    return doc


def write_report(run_dir, fmt="md", screenshots=True, screenshot_timeout=60.0):
    """Write ``DIR/report.<fmt>`` and its plots (``DIR/report/*.png``; html: ``DIR/report-html/``)
    atomically; returns the document's path."""
    if fmt not in FORMATS:
        raise UsageError(f"report: --format must be one of {', '.join(FORMATS)} (got {fmt!r})")
    run_dir, store_file, meta, data = load_campaign(run_dir)
    tag = f"{os.getpid()}-{os.urandom(3).hex()}"
    dirname = PLOT_DIRNAMES[fmt]
    tmp_dir = run_dir / f".{dirname}.tmp-{tag}"
    final_dir = run_dir / dirname
    old_dir = run_dir / f".{dirname}.old-{tag}"
    doc_path = run_dir / f"report.{fmt}"
    try:
        tmp_dir.mkdir()
    except OSError as err:
        raise UsageError(f"report: cannot write into {str(run_dir)!r} ({err.strerror or err})") from None
    try:
        doc = build(run_dir, store_file, meta, data, tmp_dir, screenshots, screenshot_timeout, dirname)
        text = doc.markdown() if fmt == "md" else doc.html(f"Validation report: {meta.get('scenario_name', '')}")
        with atomic_write(doc_path, "w", encoding="utf-8") as fh:
            fh.write(text)
            # the plots' folder replaces the old one before the document is renamed into place
            if final_dir.exists():
                os.rename(final_dir, old_dir)
            try:
                os.rename(tmp_dir, final_dir)
            except BaseException:
                if old_dir.exists():
                    os.rename(old_dir, final_dir)
                raise
    finally:
        shutil.rmtree(tmp_dir, ignore_errors=True)
        shutil.rmtree(old_dir, ignore_errors=True)
    return doc_path
