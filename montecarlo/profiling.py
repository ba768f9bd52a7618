"""``cilqg profile``: one solve split into the phases of Algorithm 1.

The kernels read a monotonic clock around each phase only when profiling is asked for (a runtime
flag: the normal path makes no clock reads).  "bookkeeping" is the rest of the solve: barrier
schedule, convergence tests, copies.  The total is checked against an unprofiled solve's time.
"""
import json
import time

import numpy as np

PHASES = ("linearization", "variance propagation", "chance transform", "backward pass",
          "forward pass and line search")


def add_profile_arguments(p):
    p.add_argument("scenario", help="built-in scenario name or path to a .toml file")
    p.add_argument("--method", default="cilqg")
    p.add_argument("--runs", type=int, default=50, help="profiled solves (default 50)")
    p.add_argument("--json", action="store_true")


def profile(scenario, method, runs):
    from cilqg.problem import solve
    problem = scenario.problem()
    t0 = time.perf_counter()
    solve(problem, method)                       # first call: kernel load or compile
    first_call_s = time.perf_counter() - t0
    plain = np.array([solve(problem, method).solve_ms for _ in range(runs)])
    per_phase = {name: [] for name in PHASES + ("total",)}
    iters = []
    for _ in range(runs):
        plan = solve(problem, method, profile=True)
        for name in per_phase:
            per_phase[name].append(1e3 * plan.profile[name])
        iters.append((plan.outer_iterations, plan.inner_iterations))
    med = {name: float(np.median(v)) for name, v in per_phase.items()}
    total = med["total"]
    phases = {name: {"median_ms": med[name], "share": med[name] / total} for name in PHASES}
    phases["bookkeeping"] = {"median_ms": total - sum(med[n] for n in PHASES),
                             "share": 1.0 - sum(med[n] for n in PHASES) / total}
    return {"scenario": scenario.name, "method": method, "runs": runs, "first_call_s": first_call_s,
            "total_ms": total, "unprofiled_median_ms": float(np.median(plain)),
            "unprofiled_p95_ms": float(np.percentile(plain, 95)),
            "outer_iterations": int(np.median([i[0] for i in iters])),
            "inner_iterations": int(np.median([i[1] for i in iters])), "phases": phases}


def run_profile(args):
    from scenarios.loader import load
    from .cli import UsageError
    from .planning_cli import method_names
    (method,) = method_names(args.method)
    if args.runs < 1:
        raise UsageError(f"--runs must be >= 1 (got {args.runs})")
    out = profile(load(args.scenario), method, args.runs)
    if args.json:
        print(json.dumps(out, indent=1))
        return 0
    print(f"{out['scenario']} / {method}: median {out['total_ms']:.3f} ms profiled, "
          f"{out['unprofiled_median_ms']:.3f} ms unprofiled (p95 {out['unprofiled_p95_ms']:.3f}); "
          f"{out['outer_iterations']} outer / {out['inner_iterations']} inner iterations; "
          f"first call {out['first_call_s']:.2f} s")
    for name, ph in out["phases"].items():
        print(f"  {name:30s} {ph['median_ms']:8.3f} ms  {100 * ph['share']:5.1f} %  {'#' * int(round(40 * ph['share']))}")
    return 0
