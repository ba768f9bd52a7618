"""``cilqg bench`` (the paper's Table I protocol; ``--replans``: closed-loop replans) and ``cilqg profile``
(one solve by phase)."""

from cilqg.problem import METHODS
from scenarios.loader import builtin_names, load

from ..errors import UsageError
from ..names import comma_names, load_scenarios, method_names
from .planning import REFINE_HELP
from ..reporting.paper import PAPER_TABLE_I
from ..reporting.timing import bench, profile, replans
from ..results.stats import REPLAN_STATUSES
from ..warmup import warm_up
from ..words import counted
from .jsonout import json_text


def _runs(value):
    if value < 1:
        raise UsageError(f"--runs must be >= 1 (got {value})")
    return value


# ------------------------------------------------------------------ bench
def add_bench_arguments(p):
    p.add_argument("--runs", type=int, default=50, help="solves per scenario and method (default 50)")
    p.add_argument("--scenarios", default=None, help="comma-separated scenario names or files (default: built-ins)")
    p.add_argument("--methods", default=None, help="comma-separated methods (default: all)")
    p.add_argument("--replans", type=int, default=None, metavar="EPISODES",
                   help="instead: the warm-started replans of EPISODES closed-loop episodes per scenario and method "
                        "(default method cilqg), next to the mean of --runs cold solves")
    p.add_argument("--refine", action="store_true", help=REFINE_HELP)
    p.add_argument("--json", action="store_true", help="print a JSON list")


def run_bench(args):
    runs = _runs(args.runs)
    if args.replans is not None and args.replans < 1:
        raise UsageError(f"--replans must be >= 1 (got {args.replans})")
    methods = method_names(args.methods) if args.methods else ["cilqg"] if args.replans else list(METHODS)
    names = builtin_names() if args.scenarios is None else comma_names(args.scenarios, "--scenarios", "scenario")
    scenarios = load_scenarios(names, "--scenarios")
    if args.refine:
        scenarios = [sc.refined() for sc in scenarios]
    compile_s = warm_up(scenarios[0].problem(), "cilqg")
    measure = ((lambda sc, m: replans(sc, m, args.replans, cold_runs=runs)) if args.replans
               else (lambda sc, m: bench(sc, m, runs)))
    rows = [{**measure(sc, m), "scenario_arg": n} for n, sc in zip(names, scenarios) for m in methods]
    if args.replans:
        return _print_replans(rows, args.json)
    for r in rows:   # the paper's Table I value [ms] beside CILQG's row of a built-in scenario, else None
        paper = PAPER_TABLE_I.get(r["scenario"]) if r["method"] == "cilqg" and _builtin(r) else None
        r["paper_ms"] = None if paper is None else {"mean": paper[0], "std": paper[1]}
    if args.json:
        print(json_text(rows, indent=1))
        return 0
    refined = ", each plan refined where it can be (--refine)" if args.refine else ""
    print(f"first call (kernel load/compile, excluded): {compile_s:.2f} s; {counted(runs, 'cold solve')} "
          f"each{refined}")
    print(f"{'':27s} {'solve time [ms]':^30s}")
    print(f"{'scenario':15s} {'method':11s} {'mean':>7s} {'std':>6s} {'median':>7s} {'p95':>7s} "
          f"{'iters':>6s} {'outer':>5s}  status      paper C++ (mean/std)")
    for r in rows:
        paper = r["paper_ms"]
        ref = f"{paper['mean']:.2f}/{paper['std']:.2f} ms" if paper else ""
        print(f"{_label(r):15s} {r['method']:11s} {r['mean_ms']:7.3f} {r['std_ms']:6.3f} {r['median_ms']:7.3f} "
              f"{r['p95_ms']:7.3f} {r['iterations']:6.1f} {r['outer_iterations']:5d}  {r['status']:11s} {ref}")
    for r in rows:
        if r["not_refined"]:
            print(f"{_label(r)} / {r['method']}: {r['not_refined']} of {r['runs']} plans not refined "
                  f"({r['not_refined_why']})")
    return 0


def _builtin(row):
    """Whether the row's scenario is the built-in one of its name (a user's file may take the same name)."""
    return row["scenario_arg"] in builtin_names()


def _label(row):
    """The row's scenario as the user named it: a built-in's name, or the file's path."""
    return row["scenario"] if _builtin(row) else row["scenario_arg"]


def _print_replans(rows, as_json):
    if as_json:
        print(json_text(rows, indent=1))
        return 0
    print("replan times [ms]; conv / infeas / recov / maxit / fallb: the replans' status (converged, infeasible, "
          "recovered, max_iterations, fallback); warm: the share of the plans that come from the warm start and "
          "their mean time; step: episode wall time per closed-loop step, outside: its part outside the solve")
    print(f"{'scenario':15s} {'method':11s} {'replans':>7s}  {'conv':>6s} {'infeas':>6s} {'recov':>6s} {'maxit':>6s} "
          f"{'fallb':>6s}"
          f"  {'warm':>6s} {'warm ms':>7s}"
          f"  {'mean':>6s} {'p95':>6s}  {'outer':>5s} {'inner':>5s}  {'cold mean':>9s} {'ratio':>5s}"
          f"  {'step':>6s} {'outside':>7s}")
    for r in rows:
        mix = r["status"]
        pct = [f"{100 * (mix[k] or 0.0):4.1f}%" for k in REPLAN_STATUSES]
        other = {k: v for k, v in mix.items() if k not in REPLAN_STATUSES}
        print(f"{_label(r):15s} {r['method']:11s} {r['replans']:7d}  {pct[0]:>6s} {pct[1]:>6s} {pct[2]:>6s} "
              f"{pct[3]:>6s} {pct[4]:>6s}  {100 * (r['starts']['warm'] or 0.0):5.1f}% "
              f"{r['warm_mean_ms'] if r['warm_mean_ms'] is not None else float('nan'):7.3f}"
              f"  {r['mean_ms']:6.3f} {r['p95_ms']:6.3f}  {r['outer_iterations']:5.2f} "
              f"{r['inner_iterations']:5.2f}  {r['cold_mean_ms']:9.3f} {r['ratio_to_cold']:5.2f}"
              f"  {r['step_ms']:6.3f} {r['outside_solver_ms']:7.3f}"
              + "".join(f"  {k} {100 * v:.1f}%" for k, v in other.items() if v))
    return 0


# ------------------------------------------------------------------ profile
def add_profile_arguments(p):
    p.add_argument("scenario", help="built-in scenario name or path to a .toml file")
    p.add_argument("--method", default="cilqg", help=f"the method to profile (default cilqg; one of {', '.join(METHODS)})")
    p.add_argument("--runs", type=int, default=50, help="profiled solves (default 50)")
    p.add_argument("--json", action="store_true", help="print one JSON object instead of the table")


def run_profile(args):
    (method,) = method_names(args.method, flag="--method", allow_many=False)
    out = profile(load(args.scenario), method, _runs(args.runs))
    if args.json:
        print(json_text(out, indent=1))
        return 0
    print(f"{out['scenario']} / {method}: median {out['total_ms']:.3f} ms in Algorithm 1's kernel, phases timed; "
          f"{out['unprofiled_median_ms']:.3f} ms per whole solve untimed, the Python around the kernel included "
          f"(p95 {out['unprofiled_p95_ms']:.3f}); {out['outer_iterations']} outer / {out['inner_iterations']} inner "
          f"iterations; first call {out['first_call_s']:.2f} s")
    for name, ph in out["phases"].items():
        print(f"  {name:30s} {ph['median_ms']:8.3f} ms  {100 * ph['share']:5.1f} %  {'#' * int(round(40 * ph['share']))}")
    return 0
