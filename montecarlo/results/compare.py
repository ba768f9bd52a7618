"""Methods side by side, from one or more run directories: the numbers a sign-off compares.

Per (run directory, scenario, method) row (``run``: the directory as given), from the store alone
(the scenario is rebuilt from its stored text), in the summary ``cilqg validate`` prints
(`weighted.run_summary`):

* ``episodes`` (measured) and ``failed_episodes`` (recorded with status error, left out of every
  number), as in ``cilqg validate --json``; the table's ``episodes`` is their sum, as validate's is;
* the verdict's worst pair, its family-wise one-sided bounds ``[L, U]`` (`stats.verdict`), the
  verdict (None, and ``no_verdict`` says why, when there is none) and the pairs left out for too few
  trials; ``estimator`` (``crude`` or ``is``) and ``interval`` (their kind, ``exact`` or
  ``asymptotic``): an importance-sampled run's rates, intervals and verdict are the weighted ones
  (`montecarlo.results.weighted`), its replan shares, passage, times and costs those of the episodes
  as drawn; ``stopping``: ``until-settled`` for a run that stops when settled, whose verdict is its
  anytime-valid test's over the episodes it looked at (the other columns count every stored one);
* the episode-violation rate, the shares of infeasible (unrecovered) and of recovered replans
  (`stats.replan_mix`, notes N30), and in the JSON (``blocked_replans``) the share of replans whose
  plan did not get past an obstacle;
* ``unmet_violation_share``: the share of the violated steps that follow a replan whose plan did
  not meet its chance constraints (``infeasible`` or ``recovered``, `stats.violations_by_replan`);
* ``passed``: the share of episodes whose vehicle got past every static obstacle (its progress
  along the reference beyond the far end of the obstacle's margin), None without static obstacles;
* the time to the stop distance, its median over all episodes with the ones that never reached it
  counted as later than any (so the median is a real one while at least half reached it), and the
  mean progress speed (distance along the reference over time, per episode), which also compares
  methods whose episodes end before the stop distance;
* the closed-loop tracking cost: ``sum_k e_k^T Q e_k + u_k^T R u_k`` over the executed steps, with
  ``e_k`` the true state's error to the reference point at its own projection (the first row of
  the planner's reference, `Scenario.reference_states`) and ``Q`` its first-step weight;
* the solve times (mean and p95 of every replan) and how many workers ran at once while they were taken
  (``workers``: the run's, then each resume's, None where not stored; `store.worker_counts`).
"""
import numpy as np

from scenarios.scenario import Scenario

from .sequential import FIXED_N, UNTIL_SETTLED
from .stats import progress_summary
from .store import Store, worker_counts, worker_text
from .weighted import run_summary

__all__ = ["compare_runs", "final_arclength", "passed_obstacles", "closed_loop_cost", "format_comparison"]


def _obstacle_ends(scenario: Scenario):
    """Arclength of the far end of each static obstacle's margin along the reference."""
    ends = []
    for ob in scenario.obstacles:
        s = [scenario.reference.project(np.asarray(v, float)) for v in ob.vertices]
        ends.append(max(s) + float(ob.margin))
    return ends


def _progress(scenario, xy):
    """Arclength along the reference of each position ``xy (n, 2)``."""
    return np.array([scenario.reference.project(p) for p in xy])


def final_arclength(scenario, true_state, valid):
    """``(E,)`` arclength along the reference of each episode's last recorded position (NaN: no step)."""
    out = np.full(true_state.shape[0], np.nan)
    for e in range(true_state.shape[0]):
        xy = true_state[e][valid[e], :2]
        if len(xy):
            out[e] = scenario.reference.project(xy[-1])
    return out


def passed_obstacles(scenario, true_state, valid):
    """``(E,)`` bools: the vehicle's progress along the reference went past every static obstacle's
    margin; None when the scenario has none."""
    ends = _obstacle_ends(scenario)
    if not ends:
        return None
    return final_arclength(scenario, true_state, valid) >= max(ends)  # NaN (no step): False


def closed_loop_cost(scenario, true_state, control, valid):
    """``(E,)`` tracking cost of the executed steps of each episode (see the module docstring)."""
    R = np.diag([scenario.cost.r_accel, scenario.cost.r_steer])
    out = np.zeros(true_state.shape[0])
    for e in range(true_state.shape[0]):
        x, u = true_state[e][valid[e]], control[e][valid[e]]
        if not len(x):
            continue
        pos, heading = scenario.reference.sample(_progress(scenario, x[:, :2]))
        ref = np.column_stack([pos, np.full(len(x), scenario.ref_speed), heading])
        err = x - ref
        err[:, 3] = (err[:, 3] + np.pi) % (2 * np.pi) - np.pi
        Q = scenario.weights(np.vstack([ref, ref[-1:]]))[:-1]  # every executed step is a stage: no terminal weight
        out[e] = float(np.einsum("ki,kij,kj->", err, Q, err) + np.einsum("ki,ij,kj->", u, R, u))
    return out


def _unmet_share(by):
    """The share of the violated steps that follow an ``infeasible`` or ``recovered`` replan (None
    without a violated step)."""
    if not by or all(v["share"] is None for v in by.values()):
        return None
    return sum(by[name]["share"] for name in ("infeasible", "recovered") if name in by)


def _row(store, method, scenario, meta):
    a = store.arrays(method)
    s = run_summary(store, method, meta, scenario, arrays=a)
    ok = a["episodes_ok"]
    states, valid = a["true_state"][ok], a["valid"][ok]
    vd = s["verdict_detail"]
    passed = passed_obstacles(scenario, states, valid)
    cost = closed_loop_cost(scenario, states, a["control"][ok], valid)
    steps = valid.sum(axis=1)
    moved = final_arclength(scenario, states, valid) - scenario.reference.project(scenario.initial_mean[:2])
    speed = moved[steps > 0] / (steps[steps > 0] * scenario.dt)
    reached = steps < int(scenario.episode_steps)
    t_stop = np.where(reached, steps * scenario.dt, np.inf)
    return {
        "scenario": scenario.name, "method": method, "episodes": s["episodes"],
        "failed_episodes": s["failed_episodes"],
        "worst": vd["worst"], "worst_rate": vd["worst_rate"], "worst_lower": vd["worst_lower"],
        "worst_upper": vd["worst_upper"], "verdict": s["verdict"], "no_verdict": s.get("no_verdict"),
        "undersampled": vd.get("undersampled"), "pairs": vd["pairs"], "estimator": s["estimator"]["name"],
        "stopping": (s.get("stopping") or {}).get("rule", FIXED_N),
        "interval": vd.get("interval") or s["rate_intervals"]["episode_violation"]["kind"],
        "episode_violation": s["episode_violation"]["rate"],
        "infeasible_replans": (s.get("replans") or {}).get("infeasible"),
        "recovered_replans": (s.get("replans") or {}).get("recovered"),
        "max_iterations_replans": (s.get("replans") or {}).get("max_iterations"),
        "blocked_replans": s.get("replans_blocked"),
        "unmet_violation_share": _unmet_share(s.get("violations_by_replan")),
        "passed": None if passed is None else float(passed.mean()),
        "reached_stop": progress_summary(ok, a["valid"], scenario.episode_steps, scenario.dt)["reached_stop"],
        "time_to_stop_median_s": float(np.median(t_stop)) if len(t_stop) else None,
        "progress_speed_mean": float(np.mean(speed)) if len(speed) else None,
        "tracking_cost_mean": float(cost.mean()) if len(cost) else None,
        "solve_ms_mean": s["solve_ms"]["mean"], "solve_ms_p95": s["solve_ms"]["p95"],
        "workers": worker_counts(meta),
    }


def compare_runs(run_dirs, load_scenario):
    """One row (dict, see the module docstring) per method of each run directory in ``run_dirs``;
    ``load_scenario(meta)`` rebuilds a run's scenario from its metadata."""
    rows = []
    for run_dir in run_dirs:
        with Store(run_dir, readonly=True) as store:
            meta = store.run_meta()
            scenario = load_scenario(meta)
            for method in meta.get("methods") or []:
                rows.append({"run": str(run_dir), **_row(store, method, scenario, meta)})
    return rows


def _pct(x, digits=2):
    return "-" if x is None else f"{100 * x:.{digits}f} %"


def _verdict(r):
    """The verdict cell: the verdict with the pairs left out for too few trials, or why there is none."""
    left = "" if r["undersampled"] is None else f" ({r['undersampled']} of {r['pairs']})"
    rule = ", until settled" if r["stopping"] == UNTIL_SETTLED else ""
    if r["verdict"] is None:
        return "no verdict" + (f": {r['no_verdict']}" if r["no_verdict"] else rule + left)
    return r["verdict"] + rule + left


def format_comparison(rows):
    """A Markdown table of `compare_runs` rows, and under it which rows are importance-sampled; rows of
    several run directories begin with their ``run`` (the directory as given)."""
    several = len({r["run"] for r in rows}) > 1
    head = (("| run " if several else "") + "| scenario | method | episodes | failed | worst pair "
            "| rate [L, U] (family-wise) | verdict (pairs left out) "
            "| episode violation | infeasible / recovered / max-iter replans | violations after those unmet "
            "| passed obstacles "
            "| time to stop (median) | progress speed | tracking cost | solve ms mean / p95 (workers at once) |")
    lines = [head, "|" + "---|" * (head.count("|") - 1)]
    for r in rows:
        worst = "-" if r["worst"] is None else f"k={r['worst'][0]} {r['worst'][1]}"
        band = "-" if r["worst_rate"] is None else (f"{_pct(r['worst_rate'])} [{_pct(r['worst_lower'])}, "
                                                     f"{_pct(r['worst_upper'])}]")
        band += " (weighted)" if r["estimator"] == "is" else ""
        t = r["time_to_stop_median_s"]
        lines.append(" | ".join([
            *([f"| {r['run']}", r["scenario"]] if several else [f"| {r['scenario']}"]), r["method"],
            str(r["episodes"] + r["failed_episodes"]), str(r["failed_episodes"]),
            worst, band,
            _verdict(r), _pct(r["episode_violation"], 1),
            f"{_pct(r['infeasible_replans'], 1)} / {_pct(r['recovered_replans'], 1)} / "
            f"{_pct(r['max_iterations_replans'], 1)}", _pct(r["unmet_violation_share"], 1),
            _pct(r["passed"], 1), "-" if t is None else ("> limit" if not np.isfinite(t) else f"{t:.1f} s"),
            "-" if r["progress_speed_mean"] is None else f"{r['progress_speed_mean']:.2f} m/s",
            "-" if r["tracking_cost_mean"] is None else f"{r['tracking_cost_mean']:.1f}",
            f"{r['solve_ms_mean']:.2f} / {r['solve_ms_p95']:.2f} ({worker_text(r['workers'])}) |"]))
    if any(r["estimator"] == "is" for r in rows):
        lines += ["", "(weighted): an importance-sampled run (`--estimator is`): its rates, intervals and verdict are "
                      "weighted, the intervals asymptotic (CLT); its replan shares, passage, times and costs are those "
                      "of the episodes as drawn."]
    return "\n".join(lines)
