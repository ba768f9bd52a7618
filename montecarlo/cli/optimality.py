"""``cilqg optimality``: each plan next to the IPOPT optimum of its method's problem from it."""
import numpy as np

from cilqg.oracle import GAP_FLOOR, INSTALL_HINT, available
from scenarios.loader import builtin_names

from ..errors import UsageError
from ..names import load_scenarios, method_names
from .planning import REFINE_HELP
from ..reporting.optimality import HOLDS_TOL, optimality
from .jsonout import json_text

DEFAULT_METHODS = "cilqg,cilqr"


def add_optimality_arguments(p):
    p.add_argument("scenarios", nargs="*", metavar="SCENARIO",
                   help="built-in scenario names or .toml files (default: the built-ins)")
    p.add_argument("--methods", default=DEFAULT_METHODS, help=f"comma-separated methods (default {DEFAULT_METHODS})")
    p.add_argument("--refine", action="store_true", help=REFINE_HELP)
    p.add_argument("--json", action="store_true", help="print a JSON list")


def run_optimality(args):
    methods = method_names(args.methods)
    scenarios = load_scenarios(args.scenarios or builtin_names(), "scenario")
    if args.refine:
        scenarios = [sc.refined() for sc in scenarios]
    if not available():
        raise UsageError(INSTALL_HINT)
    rows = [optimality(sc, m) for sc in scenarios for m in methods]
    if args.json:
        print(json_text(rows, indent=1))
        return 0
    print("gap: the plan's tracking cost over the oracle's (IPOPT from the plan); max c: the largest tightened "
          "constraint of a plan under its own belief, by Algorithms 2-3")
    print(f"(holds: the oracle's max c <= {HOLDS_TOL:g}; kkt: the gradient left after the active constraints' "
          "multipliers, relative, 0 at a local optimum)")
    print(f"{'scenario':15s} {'method':11s} {'plan cost':>9s} {'max c':>9s} {'kkt':>8s} {'oracle':>9s} {'gap':>8s}"
          f" {'max c':>9s} {'kkt':>8s} {'holds':>5s}  IPOPT status (iterations)")
    for r in rows:
        gap = f"{r['gap_pct']:+7.2f}%" if np.isfinite(r["gap_pct"]) else f"{'-':>8s}"
        unsettled = "" if r["settled"] else f"; active edges unsettled after {r['nlp_solves']} NLPs"
        print(f"{r['scenario']:15s} {r['method']:11s} {r['plan_cost']:9.3f} {r['plan_max_constraint']:+9.1e} "
              f"{r['plan_kkt_stationarity']:8.1e} {r['oracle_cost']:9.3f} {gap} "
              f"{r['oracle_max_constraint']:+9.1e} {r['oracle_kkt_stationarity']:8.1e} "
              f"{'yes' if r['holds'] else 'NO':>5s}  {r['ipopt_status']} ({r['ipopt_iterations']}){unsettled}")
    if any(not np.isfinite(r["gap_pct"]) for r in rows):
        print(f"(gap -: the oracle's cost is {GAP_FLOOR:g} or less, where a relative gap says nothing)")
    if any(r["refine_iterations"] for r in rows):
        print("(plans refined on the belief-coupled problem first, --refine)")
    return 0
