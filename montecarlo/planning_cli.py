"""``cilqg scenarios``, ``cilqg check FILE`` and ``cilqg plan SCENARIO``."""
import json

import numpy as np

from cilqg.problem import METHODS


def method_names(text, allow_many=False):
    """Parse ``--method``/``--methods``; an unknown name is a usage error naming the choices."""
    from .cli import UsageError
    names = [m.strip() for m in text.split(",") if m.strip()] if allow_many else [text]
    for name in names:
        if name not in METHODS:
            raise UsageError(f"unknown method {name!r} (choose from {', '.join(METHODS)})")
    if not names:
        raise UsageError("no method given")
    return names


# ------------------------------------------------------------------ scenarios
def add_scenarios_arguments(p):
    p.add_argument("--json", action="store_true", help="print a JSON list")


def run_scenarios(args):
    from scenarios.loader import builtin_names, load
    rows = []
    for name in builtin_names():
        sc = load(name)
        rows.append({"name": name, "description": sc.description, "path": sc.source,
                     "obstacles": len(sc.obstacles), "moving_obstacles": len(sc.moving_obstacles)})
    if args.json:
        print(json.dumps(rows, indent=2))
    else:
        for r in rows:
            print(f"{r['name']:15s} {r['description']}")
    return 0


# ------------------------------------------------------------------ check
def add_check_arguments(p):
    p.add_argument("file", help="scenario file (.toml) or built-in name")


def run_check(args):
    from scenarios.loader import load
    sc = load(args.file)
    print(f"{sc.source}: ok ({sc.name}: {len(sc.obstacles)} static and {len(sc.moving_obstacles)} moving "
          f"obstacles, N={sc.horizon}, dt={sc.dt}, p={sc.p})")
    return 0


# ------------------------------------------------------------------ plan
def add_plan_arguments(p):
    p.add_argument("scenario", help="built-in scenario name or path to a .toml file")
    p.add_argument("--method", default="cilqg", help=f"one of {', '.join(METHODS)} (default cilqg)")
    p.add_argument("--json", action="store_true", help="print the plan as one JSON object")
    p.add_argument("--plot", metavar="FILE.png", help="draw the plan with its p-confidence ellipses")


def plan_summary(scenario, method):
    """Solve from the scenario's initial belief; the dict ``cilqg plan --json`` prints."""
    from cilqg.problem import closed_loop_covariance, control_margins, plan_margins, solve, state_margins
    problem = scenario.problem()
    solve(problem, method)  # the process's first solve loads the compiled kernels: not part of the timing
    plan = solve(problem, method)
    chance, control = plan_margins(problem, plan)
    cov_closed = closed_loop_covariance(problem, plan.states, plan.controls)
    return problem, plan, {
        "scenario": scenario.name, "method": method, "p": scenario.p, "horizon": scenario.horizon,
        "dt": scenario.dt, "status": plan.status, "solve_ms": plan.solve_ms,
        "outer_iterations": plan.outer_iterations, "inner_iterations": plan.inner_iterations,
        "cost": plan.cost, "states": plan.states.tolist(), "controls": plan.controls.tolist(),
        "position_cov": plan.cov[:, :2, :2].tolist(),
        "closed_loop_position_cov": cov_closed[:, :2, :2].tolist(),
        "chance_margin": chance, "control_margin": control,
        "state_margins": state_margins(problem, plan.states, cov_closed)[:, :-1].tolist(),
        "control_margins": control_margins(problem, plan.controls).tolist(),
        "constraint_names": problem.constraint_names()[:-1],
    }


def run_plan(args):
    from scenarios.loader import load
    (method,) = method_names(args.method)
    sc = load(args.scenario)
    problem, plan, out = plan_summary(sc, method)
    if args.plot:
        from .figures import plot_plan
        plot_plan(sc, problem, {method: plan}, args.plot)
    if args.json:
        print(json.dumps(out))
        return 0
    v = np.asarray(out["states"])[:, 2]
    print(f"{sc.name} / {method}: {plan.status} in {plan.solve_ms:.2f} ms "
          f"({plan.outer_iterations} outer, {plan.inner_iterations} inner iterations), cost {plan.cost:.3f}")
    print(f"  chance_margin  {out['chance_margin']:+.4f}  (<= 0: every state chance constraint holds as planned)")
    print(f"  control_margin {out['control_margin']:+.4f}  (<= 0: every control chance constraint holds)")
    print(f"  speed min/end  {v.min():.2f} / {v[-1]:.2f} m/s, final position "
          f"({out['states'][-1][0]:.1f}, {out['states'][-1][1]:.1f})")
    if args.plot:
        print(f"  plot: {args.plot}")
    return 0
