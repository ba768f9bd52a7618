"""``cilqg scenarios``, ``cilqg check FILE`` and ``cilqg plan SCENARIO``."""

import numpy as np

from cilqg.problem import METHODS
from scenarios.loader import builtin_names, load, scenario_format, start_in_margins

from ..names import method_names
from ..reporting.planning import plan_summary, plot_plan
from ..files import png_file
from ..words import counted, signed
from .jsonout import json_text

REFINE_HELP = "refine each plan on the belief-coupled problem (cilqg.refine, notes N31): a local optimum, slower"


# ------------------------------------------------------------------ scenarios
def add_scenarios_arguments(p):
    p.add_argument("--json", action="store_true", help="print a JSON list")
    p.add_argument("--format", action="store_true", help="print the scenario file format (every key, its unit "
                                                         "and range) instead")


def run_scenarios(args):
    if args.format:
        print(scenario_format())
        return 0
    rows = []
    for name in builtin_names():
        sc = load(name)
        rows.append({"name": name, "description": sc.description, "path": sc.source,
                     "obstacles": len(sc.obstacles), "moving_obstacles": len(sc.moving_obstacles)})
    if args.json:
        print(json_text(rows, indent=2))
    else:
        for r in rows:
            print(f"{r['name']:15s} {r['description']}")
    return 0


# ------------------------------------------------------------------ check
def add_check_arguments(p):
    p.add_argument("file", help="scenario file (.toml) or built-in name")


def run_check(args):
    sc = load(args.file)
    print(f"{sc.source}: ok ({sc.name}: {counted(len(sc.obstacles), 'static obstacle')} and "
          f"{counted(len(sc.moving_obstacles), 'moving obstacle')}, N={sc.horizon}, dt={sc.dt}, p={sc.p})")
    for note in start_in_margins(sc):
        print(f"  note: {note}: every episode begins with that chance constraint violated")
    return 0


# ------------------------------------------------------------------ plan
def add_plan_arguments(p):
    p.add_argument("scenario", help="built-in scenario name or path to a .toml file")
    p.add_argument("--method", default="cilqg", help=f"one of {', '.join(METHODS)} (default cilqg)")
    p.add_argument("--json", action="store_true", help="print the plan as one JSON object")
    p.add_argument("--plot", metavar="FILE.png", help="draw the plan with its p-confidence ellipses")
    p.add_argument("--refine", action="store_true", help=REFINE_HELP)


def _holds(margin, kind):
    """What a plan's largest margin of ``kind`` says: every such chance constraint holds (<= 0) or not."""
    return (f"<= 0: every {kind} chance constraint holds" if margin <= 0.0 else
            f"> 0: a {kind} chance constraint does not hold")


def _beyond_the_bounds(sc, plan, v):
    """What of a plan (most likely an infeasible one) a vehicle cannot do: controls outside the control
    bounds, which the closed loop limits to them (`montecarlo.loop.simulator.command`), and a speed
    below 0 (the planner's hard bound; the vehicle never reverses)."""
    a, kappa = plan.controls[:, 0], np.tan(plan.controls[:, 1]) / sc.wheelbase
    lines = []
    for name, x, (lo, hi), unit in (("acceleration", a, sc.accel_bounds, "m/s^2"),
                                    ("curvature", kappa, sc.curvature_bounds, "1/m")):
        if x.min() < lo or x.max() > hi:
            lines.append(f"its {name} leaves its bounds ({x.min():.4g} .. {x.max():.4g} {unit} against "
                         f"[{lo:g}, {hi:g}]): in closed loop it is commanded within them")
    if v.min() < 0.0:
        lines.append("its speed goes below 0 (the hard bound v >= 0; the vehicle never reverses)")
    return lines


def run_plan(args):
    (method,) = method_names(args.method, flag="--method", allow_many=False)
    if args.plot is not None:
        png_file(args.plot, "--plot")   # before the solve
    sc = load(args.scenario)
    if args.refine:
        sc = sc.refined()
    problem, plan, out = plan_summary(sc, method)
    if args.plot is not None:
        plot_plan(sc, problem, {method: plan}, args.plot)
    if args.json:
        print(json_text(out))
        return 0
    v = np.asarray(out["states"])[:, 2]
    refined = f", refined in {counted(plan.refine_iterations, 'iteration')}" if plan.refine_iterations else ""
    print(f"{sc.name} / {method}: {plan.status} in {plan.solve_ms:.2f} ms "
          f"({plan.outer_iterations} outer, {plan.inner_iterations} inner iterations{refined}), tracking cost "
          f"{plan.cost:.3f} (+ barrier {plan.barrier_cost:.3f})")
    if plan.blocked:
        print(f"  the plan stops before it gets past {plan.blocked_by}")
    if plan.not_refined:
        print(f"  not refined (--refine): {plan.not_refined}")
    chance, control = out["chance_margin"], out["control_margin"]
    if np.isfinite(chance):
        print(f"  chance_margin  {signed(chance)}  ({_holds(chance, 'state')} under the closed-loop belief)")
    else:
        print("  chance_margin  -        (the scenario has no state chance constraint)")
    print(f"  control_margin {signed(control)}  ({_holds(control, 'control')})")
    print(f"  speed min/end  {v.min():.2f} / {v[-1]:.2f} m/s, final position "
          f"({out['states'][-1][0]:.1f}, {out['states'][-1][1]:.1f})")
    for line in _beyond_the_bounds(sc, plan, v):
        print(f"  {line}")
    if args.plot is not None:
        print(f"  plot: {args.plot}")
    return 0
