"""Solve-time measurements: the paper's Table I protocol (`bench`), one solve split into the
phases of Algorithm 1 (`profile`), and the warm-started replans of closed-loop episodes (`replans`).

Every scenario is solved from its initial belief (a cold start, as in the paper).  The first solve
of a process loads or compiles the kernels (`montecarlo.warmup`); that time is measured apart and
excluded.  The kernels read a monotonic clock around each phase only when profiling is asked for
(a runtime flag: the normal path makes no clock reads).  "bookkeeping" is the rest of the solve:
barrier schedule, convergence tests, copies.
"""
import numpy as np

from cilqg.problem import solve
from cilqg.timing import PHASE_NAMES

from ..loop.episode import run_episode
from ..results.stats import replan_mix, start_mix
from ..warmup import warm_up

__all__ = ["bench", "profile", "replans", "PHASES"]

#: The profiled phases of Algorithm 1 (the planner's names, without its "total").
PHASES = tuple(n for n in PHASE_NAMES if n != "total")


def bench(scenario, method, runs):
    """``runs`` cold solves of ``scenario`` with ``method``: solve-time statistics [ms]; with the
    scenario's ``refine``, how many plans were not refined and why (`cilqg.problem.not_refinable`)."""
    problem = scenario.problem()
    warm_up(problem, method)
    ms, iters, not_refined = [], [], []
    for _ in range(runs):
        plan = solve(problem, method)
        ms.append(plan.solve_ms)
        iters.append(plan.inner_iterations)
        not_refined += [plan.not_refined] if plan.not_refined else []
    ms = np.asarray(ms)
    return {"scenario": scenario.name, "method": method, "runs": runs, "mean_ms": float(ms.mean()),
            "std_ms": float(ms.std(ddof=1)) if runs > 1 else 0.0, "median_ms": float(np.median(ms)),
            "p95_ms": float(np.percentile(ms, 95)), "iterations": float(np.mean(iters)),
            "outer_iterations": plan.outer_iterations, "status": plan.status,
            "refine": bool(problem.settings.refine), "not_refined": len(not_refined),
            "not_refined_why": not_refined[0] if not_refined else None}


def profile(scenario, method, runs):
    """``runs`` profiled solves: the median time of each phase of Algorithm 1 and of the kernel's whole
    run (``total_ms``, the phase timer's), next to the median and p95 of ``runs`` solves without the
    timer (``unprofiled_*``: `Plan.solve_ms`, which also counts the Python around the kernel).  The
    two medians are different measures: neither is the other plus the timer's cost."""
    problem = scenario.problem()
    first_call_s = warm_up(problem, method)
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


def replans(scenario, method, episodes, seed=0, cold_runs=20):
    """The replans of ``episodes`` closed-loop episodes (`montecarlo.loop.episode.run_episode`, each
    warm started from the previous plan shifted), next to ``cold_runs`` cold solves (`bench`) of the
    scenario's initial belief: the replans' status mix (`replan_mix`), where their plans came from
    (`start_mix`) and the mean time of those from the warm start, mean and p95 solve time [ms],
    mean outer and inner iterations (all replans, and the converged ones), and the ratio of the
    mean replan time to the cold mean.  Throughput: ``step_ms``, the episodes' wall time per
    closed-loop step, of which ``outside_solver_ms`` is spent outside the solve (building the
    problem, the simulator, filterpy's EKF, the records), and ``episode_s``, the mean episode."""
    problem = scenario.problem()
    warm_up(problem, method)   # a cold solve and a warm replan: their kernels' first call is not a replan's time
    # one discarded episode, after the measured ones' indices: the simulator's and the EKF's kernels load in
    # it (with no cache, their compilation had made the first scenario's step 31 ms, 1.3 ms once loaded)
    run_episode(scenario, method, episodes, seed, keep_plans=False)
    results = [run_episode(scenario, method, i, seed, keep_plans=False) for i in range(episodes)]
    steps = [s for r in results for s in r.steps]
    wall_ms, n_steps = 1e3 * sum(r.elapsed_s for r in results), max(len(steps), 1)
    status = np.array([s.status for s in steps], dtype=object)
    start = np.array([s.start for s in steps], dtype=object)
    ms = np.array([s.solve_ms for s in steps], float)
    outer = np.array([s.outer_iterations for s in steps], float)
    inner = np.array([s.inner_iterations for s in steps], float)
    conv = status == "converged"
    solved = np.isfinite(ms)
    cold = bench(scenario, method, cold_runs)

    def mean(x):
        return float(x.mean()) if x.size else None

    mean_ms = mean(ms[solved])
    return {"scenario": scenario.name, "method": method, "episodes": episodes, "replans": int(status.size),
            "status": replan_mix(status), "starts": start_mix(start),
            "warm_mean_ms": mean(ms[solved & (start == "warm")]), "mean_ms": mean_ms,
            "p95_ms": float(np.percentile(ms[solved], 95)) if solved.any() else None,
            "outer_iterations": mean(outer[solved]), "inner_iterations": mean(inner[solved]),
            "converged_outer_iterations": mean(outer[conv]), "converged_inner_iterations": mean(inner[conv]),
            "cold_mean_ms": cold["mean_ms"], "cold_median_ms": cold["median_ms"],
            "cold_outer_iterations": cold["outer_iterations"], "cold_inner_iterations": cold["iterations"],
            "ratio_to_cold": None if mean_ms is None else mean_ms / cold["mean_ms"],
            "step_ms": wall_ms / n_steps, "outside_solver_ms": (wall_ms - float(ms[solved].sum())) / n_steps,
            "episode_s": wall_ms / 1e3 / episodes}
