"""``cilqg bench``: the paper's Table I protocol for every scenario and method.

Each scenario is solved ``--runs`` times from its initial belief (a cold start, as in the paper).
The first call of each kernel loads or compiles it; that time is measured apart and excluded.
"""
import json
import time

import numpy as np

# the paper's C++ on a 3.1 GHz i9-9900 (Table I): mean [ms], std [ms]
PAPER_TABLE_I = {"two-static": (5.56, 0.93), "curved-static": (4.26, 0.69), "dynamic": (29.0, 3.27)}


def add_bench_arguments(p):
    p.add_argument("--runs", type=int, default=50, help="solves per scenario and method (default 50)")
    p.add_argument("--scenarios", default=None, help="comma-separated scenario names or files (default: built-ins)")
    p.add_argument("--methods", default=None, help="comma-separated methods (default: all)")
    p.add_argument("--json", action="store_true", help="print a JSON list")


def first_call_seconds(problem):
    """Wall time of the very first solve in this process (kernel loading or compiling included)."""
    from cilqg.problem import solve
    t0 = time.perf_counter()
    solve(problem, "cilqg")
    return time.perf_counter() - t0


def bench(scenario, method, runs):
    from cilqg.problem import solve
    problem = scenario.problem()
    ms, iters = [], []
    for _ in range(runs):
        plan = solve(problem, method)
        ms.append(plan.solve_ms)
        iters.append(plan.inner_iterations)
    ms = np.asarray(ms)
    return {"scenario": scenario.name, "method": method, "runs": runs, "mean_ms": float(ms.mean()),
            "std_ms": float(ms.std(ddof=1)) if runs > 1 else 0.0, "median_ms": float(np.median(ms)),
            "p95_ms": float(np.percentile(ms, 95)), "iterations": float(np.mean(iters)),
            "outer_iterations": plan.outer_iterations, "status": plan.status}


def run_bench(args):
    from cilqg.problem import METHODS
    from scenarios.loader import builtin_names, load
    from .cli import UsageError
    from .planning_cli import method_names
    if args.runs < 1:
        raise UsageError(f"--runs must be >= 1 (got {args.runs})")
    methods = method_names(args.methods, allow_many=True) if args.methods else list(METHODS)
    names = [s.strip() for s in args.scenarios.split(",")] if args.scenarios else builtin_names()
    scenarios = [load(n) for n in names]
    compile_s = first_call_seconds(scenarios[0].problem())
    rows = [bench(sc, m, args.runs) for sc in scenarios for m in methods]
    if args.json:
        print(json.dumps(rows, indent=1))
        return 0
    print(f"first call (kernel load/compile, excluded): {compile_s:.2f} s; {args.runs} cold solves each")
    print(f"{'scenario':15s} {'method':11s} {'mean':>7s} {'std':>6s} {'median':>7s} {'p95':>7s} "
          f"{'iters':>6s} {'outer':>5s}  status      paper C++ (mean/std)")
    for r in rows:
        paper = PAPER_TABLE_I.get(r["scenario"]) if r["method"] == "cilqg" else None
        ref = f"{paper[0]:.2f}/{paper[1]:.2f} ms" if paper else ""
        print(f"{r['scenario']:15s} {r['method']:11s} {r['mean_ms']:7.3f} {r['std_ms']:6.3f} {r['median_ms']:7.3f} "
              f"{r['p95_ms']:7.3f} {r['iterations']:6.1f} {r['outer_iterations']:5d}  {r['status']:11s} {ref}")
    return 0
