"""``cilqg validate``: a closed-loop Monte Carlo validation campaign, printed as a table or JSON.

Exit status: 0 when the campaign ran, 1 when it stopped on an error (a crashed worker, a Dask
cluster without workers) or when not one episode of any method could be measured (all failed),
2 for a usage error, 130 on Ctrl-C and 143 on SIGTERM (both a clean stop that prints how to resume).
"""
import functools
import signal
import sys

from cilqg.interrupts import handling
from cilqg.problem import METHODS

from ..errors import CampaignAborted, UsageError
from ..results.sequential import UNTIL_SETTLED, mark_fixed_n
from ..results.store import Store, episodes_text
from ..results.weighted import ASYMPTOTIC
from ..runs.backends import BACKENDS, WORKERS_LOST_GRACE_S
from ..runs.campaign import DEFAULT_EPISODES, DEFAULT_SEED, MAX_EPISODES, run_campaign
from ..runs.importance import ESTIMATORS, MIN_PILOT, check_estimator_name
from ..runs.sequential import DEFAULT_BATCH, DEFAULT_MAX_EPISODES, run_until_settled, stops_when_settled
from ..words import counted
from .jsonout import json_text

EXIT_SIGTERM = 128 + signal.SIGTERM


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised in the main thread like Ctrl-C so that the campaign stops the same clean way."""


def sigterm_as_interrupt():
    """While the block runs, the first SIGTERM raises `Terminated` (later ones are ignored while
    the campaign stops), after the solve under way (`cilqg.interrupts`); the previous handler comes
    back afterwards."""
    def handler(signum, frame):
        signal.signal(signal.SIGTERM, signal.SIG_IGN)
        raise Terminated(f"signal {signum}")

    return handling(signal.SIGTERM, handler)


def _pct(x, digits=2):
    return "-" if x is None else f"{100.0 * x:.{digits}f}%"


def _num(x, fmt):
    return "-" if x is None else format(x, fmt)


def _cells(s):
    sv, ev, nees, sm = s["step_violation"], s["episode_violation"], s["nees"], s["solve_ms"]
    worst = "-" if sv["worst_step"] is None else f"k={sv['worst_step']} {sv['worst_constraint']}"
    band = nees["band95"]
    nees_txt = _num(nees["mean"], ".2f")
    if band is not None and nees["mean"] is not None:
        flag = " low" if nees["mean"] < band[0] else " HIGH" if nees["mean"] > band[1] else ""
        nees_txt += f" [{band[0]:.2f}, {band[1]:.2f}]{flag}"
    verdict = s["verdict"]
    settle = (s.get("verdict_detail") or {}).get("episodes_to_settle")
    failed, total = s["failed_episodes"], s["episodes"] + s["failed_episodes"]
    return [
        f"{total}",
        "0" if not failed else f"all {failed}" if failed == total else f"{failed} of {total}",
        "-" if sv["max_rate"] is None else f"{_pct(sv['max_rate'])} (uncorrected U95 {_pct(sv['max_rate_upper95'])})",
        worst,
        "-" if ev["rate"] is None else f"{_pct(ev['rate'], 1)} [{_pct(ev['lower95'], 1)}, {_pct(ev['upper95'], 1)}]",
        _pct(s["collision_rate"]),
        _pct(s["control_violation_rate"]),
        "-" if s.get("commands_limited") is None else _pct(s["commands_limited"]),
        nees_txt,
        " / ".join(_num(sm[k], ".1f") for k in ("mean", "p95", "max")),
        _replans(s.get("replans")),
        _after(s.get("violations_by_replan"), "rate"),
        _after(s.get("violations_by_replan"), "share"),
        _replans(s.get("replan_starts")),
        "-" if s.get("replans_blocked") is None else f"{100.0 * s['replans_blocked']:.1f} %",
        _relaxation(s.get("recovery_relaxation")),
        _progress(s.get("progress")),
        "no verdict" if verdict is None else verdict.upper() if verdict == "violated" else verdict,
        f"~{settle}" if verdict == "inconclusive" and settle else "-",
        _undersampled(s.get("verdict_detail") or {}),
        _stopping(s.get("stopping"), s["verdict_detail"].get("interval")),
    ] + (_is_cells(s) if (s.get("estimator") or {}).get("name") == "is" else [])


def _is_cells(s):
    """The rows of an importance-sampled method (`_IS_ROW_LABELS`)."""
    est = s["estimator"]

    def ess(e):
        return "-" if e is None else f"{e['failure_ess']:.0f} / {e['weight_ess']:.0f}"

    def rel(e):
        return "-" if e is None or e["relative_se"] is None else f"{100 * e['relative_se']:.1f}%"

    prop = est["proposal"]
    return [ess(est["worst_pair"]), rel(est["worst_pair"]), ess(est["any"]), rel(est["any"]),
            f"{prop['components']} shifts, alpha0 {prop['alpha0']:g}, pilot {prop['pilot']['episodes']}"]


def _progress(pr):
    """Share of episodes that reached the stop distance, and their mean time to it."""
    if not pr or pr["reached_stop"] is None:
        return "-"
    t = pr["time_to_stop_s"]["mean"]
    return f"{_pct(pr['reached_stop'], 1)} / " + ("-" if t is None else f"{t:.1f} s")


def _undersampled(vd):
    """Pairs with too few trials to ever show "holds", and the trials a pair needs."""
    if not vd.get("min_trials"):
        return "-"
    return f"{vd['undersampled']} of {vd['pairs']} (< {vd['min_trials']} trials)"


def _replans(mix):
    """The replan status mix as ``conv/infeas/recov/maxit/fallback`` percentages (any other status appended),
    or the same of the starts the plans came from (`stats.start_mix`)."""
    if not mix or next(iter(mix.values())) is None:
        return "-"
    return " / ".join(f"{100.0 * share:.0f}" for share in mix.values()) + " %"


def _after(by, key):
    """`_replans`' order for `violations_by_replan`'s ``rate`` (violated steps per step after each
    status, in %, to two decimals) or ``share`` (of all violated steps, in %); ``-`` where undefined."""
    if not by:
        return "-"
    digits = ".2f" if key == "rate" else ".0f"
    return " / ".join("-" if v[key] is None else f"{100.0 * v[key]:{digits}}" for v in by.values()) + " %"


def _relaxation(r):
    """The recovered replans' relaxation (notes N30) as ``p50 / p95 m``, ``-`` when there is none."""
    if not r or not r["n"]:
        return "-"
    return f"{r['p50']:.3f} / {r['p95']:.3f} m"


def _stopping(st, interval=None):
    """Which stopping rule produced the verdict: a fixed episode count (exact Clopper-Pearson, or the
    asymptotic intervals of importance sampling), or stopped once settled."""
    if interval == ASYMPTOTIC:
        return "fixed n (IS, asymptotic)"
    if not st or st["rule"] == "fixed-n":
        return "fixed n (exact CP)"
    n = st["decided_at_episode"]
    return "anytime-valid: " + (f"settled at {n}" if n is not None else "not settled")


_ROW_LABELS = ("episodes", "failed", "max step violation rate", "  worst step / constraint", "episode violation [95%]",
               "collision rate", "control violation rate", "  commands limited to the bounds",
               "NEES mean [95% band]", "solve ms mean / p95 / max",
               "replans conv / infeas / recov / maxit / fallback", "  violated steps after each, per step",
               "  share of all violated steps", "  plan from start warm / cold / braking / detour",
               "  plan stops before an obstacle",
               "  recovered: relaxation p50 / p95",
               "reached stop distance / mean time", "verdict", "  episodes to settle",
               "  pairs left out: too few trials", "  stopping rule")
#: More rows when a method was importance-sampled (``--estimator is``).
_IS_ROW_LABELS = ("IS worst pair failure ESS / ESS", "IS worst pair relative SE", "IS any-violation failure ESS / ESS",
                  "IS any-violation relative SE", "IS proposal")


def _episodes(summary):
    """`episodes_text` of the methods' episodes (failed ones included), none requested until settled."""
    methods = summary["methods"].values()
    settled = any((s.get("stopping") or {}).get("rule") == UNTIL_SETTLED for s in methods)
    return episodes_text({m: s["episodes"] + s["failed_episodes"] for m, s in summary["methods"].items()},
                         None if settled else summary["episodes"])


def format_table(summary):
    """The human-readable report of a `run_campaign` dict: one column per method."""
    methods = list(summary["methods"])
    cols = [_cells(summary["methods"][m]) for m in methods]
    weighted = summary.get("estimator") == "is"
    labels = _ROW_LABELS + (_IS_ROW_LABELS if weighted else ())
    w0 = max(len(r) for r in labels)
    widths = [max(len(m), *(len(c) for c in col)) for m, col in zip(methods, cols)]
    target = 1.0 - summary["p"]
    lines = [f"{summary['scenario']}: p = {summary['p']:g} (each step & constraint violated with probability "
             f"<= {target:.3g}), {_episodes(summary)}, seed {summary['seed']}"]
    if weighted:
        lines.append("estimator: importance sampling (defensive mixture fitted on a crude pilot); every rate, "
                     "interval and verdict below is weighted, intervals asymptotic (CLT)")
    lines.append("")
    lines.append("  ".join([" " * w0] + [m.rjust(w) for m, w in zip(methods, widths)]).rstrip())
    for r, label in enumerate(labels):
        lines.append("  ".join([label.ljust(w0)] + [col[r].rjust(w) for col, w in zip(cols, widths)]).rstrip())
    failed = [(m, s) for m, s in summary["methods"].items() if s["failed_episodes"]]
    refused = [(m, s["no_verdict"]) for m, s in summary["methods"].items()   # all failed: said below
               if s["verdict"] is None and s.get("no_verdict") and (weighted or s["episodes"])]
    if failed or refused:
        lines.append("")
    for m, why in refused:
        lines.append(f"{m}: no verdict: {why}")
    for m, s in failed:
        total = s["episodes"] + s["failed_episodes"]
        what = "no verdict" if s["verdict"] is None else f"verdict from the {s['episodes']} others"
        lines.append(f"{m}: {s['failed_episodes']} of {total} episodes FAILED ({what}); first error: "
                     f"{s['first_error']}")
    rate = summary.get("episodes_per_s")
    lines += ["", f"run dir: {summary['run_dir']}  ({counted(summary['episodes_run'], 'episode')} run in "
                  f"{summary['elapsed_s']:.1f} s" + (f", {rate:.2f} episodes/s)" if rate else ")")]
    return "\n".join(lines)


def _failure_lines(store_file, limit=5):
    """A few ``failed episode method-index: error line`` of failed episodes, from the store the campaign
    has just written."""
    with Store(store_file, readonly=True) as st:
        bad = st.failures(limit=limit)
        n_bad = st.count(failed=True)
    out = [f"failed episode {m}-{i}: {line}" for m, i, line in bad]
    if n_bad > limit:
        out.append(f"... and {n_bad - limit} more (see the episodes table of {store_file})")
    return out


def nothing_measured(summary):
    """The one-line reason when no method has a single measured episode, else None."""
    methods = summary["methods"]
    if not methods or any(s["episodes"] for s in methods.values()):
        return None
    failed = sum(s["failed_episodes"] for s in methods.values())
    first = next(((m, s["first_error"]) for m, s in methods.items() if s["first_error"]), None)
    tail = f"; first error ({first[0]}): {first[1]}" if first else ""
    return (f"no episode could be measured, no verdict: all {counted(failed, 'episode')} of {', '.join(methods)} "
            f"failed{tail}")


def add_validate_arguments(p):
    p.add_argument("scenario", help="built-in scenario name or path to a .toml file")
    p.add_argument("--methods", default=None, help=f"comma-separated (default: all of {','.join(METHODS)})")
    p.add_argument("--episodes", type=int, default=None,
                   help=f"episodes per method (default {DEFAULT_EPISODES}, at most {MAX_EPISODES})")
    p.add_argument("--jobs", type=int, default=None,
                   help="worker processes (default: all cores; 1 = in-process; clamped to the cores and the "
                        "episodes to run)")
    p.add_argument("--seed", type=int, default=None, help=f"campaign seed (default {DEFAULT_SEED})")
    p.add_argument("--out", default=None, help="run directory (default logs/<scenario>-<UTC time>)")
    p.add_argument("--resume", action="store_true", help="continue the campaign stored in --out DIR")
    p.add_argument("--log", default=None, metavar="none|violations|sample:K|all",
                   help="which episodes to record as MCAP + Rerun files (default none)")
    p.add_argument("--backend", default="loky", choices=BACKENDS, help="process pool (default loky)")
    p.add_argument("--scheduler", default=None, metavar="ADDRESS", help="Dask scheduler (with --backend dask)")
    p.add_argument("--on-workers-lost", default=None, metavar="wait|stop|stop:SECONDS",
                   help=f"(Dask) when no worker is left: wait for one, or stop after {WORKERS_LOST_GRACE_S:g} s "
                        "(or SECONDS) without one (default stop)")
    p.add_argument("--json", action="store_true", help="print one JSON object instead of the table")
    p.add_argument("--until-settled", action="store_true",
                   help="run batches until each method's anytime-valid verdict settles (instead of --episodes)")
    p.add_argument("--max-episodes", type=int, default=None,
                   help=f"with --until-settled: episodes per method at most (default {DEFAULT_MAX_EPISODES})")
    p.add_argument("--batch", type=int, default=None,
                   help=f"with --until-settled: episodes per method between looks (default {DEFAULT_BATCH})")
    p.add_argument("--estimator", default=None, metavar="|".join(ESTIMATORS),
                   help="crude Monte Carlo (default; exact Clopper-Pearson intervals) or importance sampling: a "
                        "crude pilot fits a defensive mixture of mean shifts aimed at the likeliest violations, "
                        "the episodes are drawn from it and weighted (asymptotic intervals; no verdict unless the "
                        "failure ESS is >= 100 and the relative SE <= 10 %%)")
    p.add_argument("--pilot", type=int, default=None,
                   help=f"with --estimator is: crude pilot episodes per method (>= {MIN_PILOT}; default 2 (d + 1), "
                        "d the scenario's number of noise inputs per episode).  Each pair's margins are fitted "
                        "linearly on the inputs drawn before its step: the fit is meaningful only with more pilot "
                        "episodes than those inputs, fewer fall back to a ridge fit that aims the shifts off target")


def _fixed_n(*args, **kwargs):
    """`run_campaign`, each crude method's verdict labelled as a fixed-n one (`mark_fixed_n`; an
    importance-sampled one is labelled by `montecarlo.results.weighted`)."""
    res = run_campaign(*args, **kwargs)
    for s in res["methods"].values():
        if s["estimator"]["name"] == "crude":
            mark_fixed_n(s)
    return res


def _campaign(args):
    """`_fixed_n`, or with ``--until-settled`` `run_until_settled` with its flags bound; a ``--resume`` of
    a run that stops when settled continues its test (`stops_when_settled`)."""
    if args.resume and not args.until_settled and stops_when_settled(args.out):
        if args.episodes is not None:
            raise UsageError(f"--episodes: the run in {args.out!r} stops when its verdict is settled "
                             "(--until-settled); resume it without --episodes (--max-episodes raises its limit)")
        args.until_settled = True
    if args.until_settled:
        check_estimator_name(args.estimator)
        if args.estimator == "is" or args.pilot is not None:
            raise UsageError("--estimator is and --pilot cannot be combined with --until-settled (its anytime-valid "
                             "test is for crude episodes)")
        return functools.partial(run_until_settled, max_episodes=args.max_episodes, batch=args.batch)
    if args.max_episodes is not None or args.batch is not None:
        raise UsageError("--max-episodes and --batch need --until-settled")
    return functools.partial(_fixed_n, estimator=args.estimator, pilot=args.pilot)


def run_validate(args):
    campaign = _campaign(args)
    try:
        with sigterm_as_interrupt():
            res = campaign(args.scenario, methods=args.methods, episodes=args.episodes, jobs=args.jobs,
                           seed=args.seed, out=args.out, resume=args.resume, log=args.log, backend=args.backend,
                           scheduler=args.scheduler, on_workers_lost=args.on_workers_lost,
                           progress=not args.json, announce=True)
    except KeyboardInterrupt as exc:  # Ctrl-C, or SIGTERM (`Terminated`)
        if not getattr(exc, "resume_hint_printed", False):  # stopped before its episodes began
            print("cilqg: interrupted", file=sys.stderr)
        return EXIT_SIGTERM if isinstance(exc, Terminated) else 130
    except CampaignAborted as exc:
        print(f"cilqg: error: {exc}", file=sys.stderr)
        return 1
    if args.json:
        print(json_text(res))
    else:
        print(format_table(res))
        for line in _failure_lines(res["store"]):
            print(line)
    reason = nothing_measured(res)
    if reason:
        print(f"cilqg: error: {reason}", file=sys.stderr)
        return 1
    return 0
