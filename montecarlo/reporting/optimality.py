"""How far a plan is from the optimum of its method's own problem (``cilqg optimality``).

Each scenario is planned from its initial belief (a cold start, as in ``cilqg plan``), then
`cilqg.oracle.solve_oracle` solves the belief-coupled NLP of the same method with IPOPT from that
plan.  The gap is the plan's excess tracking cost over the oracle's, relative to the oracle's; the
oracle's solution is judged by the project's own Algorithms 2-3 (its largest tightened constraint
under its own belief), so a lower cost bought by a violated constraint shows.  Both are also put to
the project's first-order test, `cilqg.kkt.kkt_residual`: what is left of the gradient of the
tracking cost after the best non-negative multipliers of the active constraints (0 at a KKT point).
"""
from types import SimpleNamespace

from cilqg.kkt import kkt_residual
from cilqg.oracle import solve_oracle
from cilqg.problem import plan_margins, solve

from ..warmup import warm_up

__all__ = ["optimality", "HOLDS_TOL"]

#: A constraint value up to this still counts as holding: IPOPT ends on active constraints at ~1e-9.
HOLDS_TOL = 1e-6


def optimality(scenario, method):
    """The plan of ``scenario`` by ``method`` next to the oracle's optimum from it, as one dict."""
    problem = scenario.problem()
    warm_up(problem, method)
    plan = solve(problem, method)
    r = solve_oracle(problem, method, plan.states, plan.controls)
    closed_chance, _ = plan_margins(problem, plan)
    oracle_closed_chance, _ = plan_margins(problem, SimpleNamespace(states=r.states, controls=r.controls))
    plan_kkt, oracle_kkt = kkt_residual(problem, method, plan.controls), kkt_residual(problem, method, r.controls)
    return {"scenario": scenario.name, "method": method, "plan_status": plan.status,
            "refine_iterations": plan.refine_iterations, "plan_solve_ms": plan.solve_ms,
            "plan_cost": r.start_cost, "plan_max_constraint": r.start_max_constraint,
            "plan_closed_loop_chance_margin": closed_chance,
            "oracle_cost": r.cost, "gap_pct": 100.0 * r.gap, "oracle_max_constraint": r.max_constraint,
            "holds": bool(r.max_constraint <= HOLDS_TOL), "oracle_closed_loop_chance_margin": oracle_closed_chance,
            "ipopt_status": r.status, "ipopt_success": r.success, "ipopt_iterations": r.iterations,
            "nlp_solves": r.solves, "features_changed": r.features_changed, "settled": r.settled,
            "dynamics_defect": r.defect,
            "oracle_seconds": r.seconds, "plan_kkt_stationarity": plan_kkt.stationarity,
            "oracle_kkt_stationarity": oracle_kkt.stationarity}
