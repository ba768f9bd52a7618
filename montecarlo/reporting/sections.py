"""The sections of the validation report, in the order a reviewer reads them (`SECTIONS`).

The verdicts come first, with the stopping rule behind each and the key plot (the violation rate per
step), then the sequential test look by look (until-settled campaigns; one line otherwise); the
evidence behind them follows (paths, estimator consistency, solve times, iterations, calibration,
worst episodes); the run parameters close the report, with the scenario's stored text folded away.
Each ``section_*`` function appends its heading, plots and tables to a
`montecarlo.reporting.document.Doc`; ``rel(key)`` turns a key of
`montecarlo.reporting.report.PLOT_FILES` (or ``SEQUENTIAL_PLOT_FILES``) into the plot's path
relative to the report.
"""
import hashlib
import shlex

import numpy as np
from scipy.stats import chi2

from ..results.stats import NO_STATE_CONSTRAINTS, PLAN_STARTS, nees_band, start_mix
from ..results.store import episodes_text, worker_counts, worker_text
from ..words import counted
from .data import constraint_names, sequential_state
from .derived import cold_solves, per_step_band, progress, solve_values
from .document import (decided_text, fmt_band, fmt_num, fmt_rate, is_sequential, stopping_text, timed_with_text,
                       undersampled_text, verdict_text)
from .fan import MAX_FAN_PATHS
from .paper import PAPER_TABLE_I

__all__ = ["SECTIONS", "summary_line", "section_verdicts", "section_sequential", "section_fan", "section_nees",
           "section_solve", "section_iterations", "section_calibration", "section_worst", "section_params"]

SECTIONS = ("1. Verdicts and violation rate per step", "2. Sequential test", "3. Trajectory fan",
            "4. NEES per step", "5. Solve time", "6. Iterations per replan",
            "7. Calibration of the one-step prediction", "8. Worst episodes", "9. Run parameters")


def _episodes_phrase(meta, data):
    """`episodes_text` of the methods' episodes, or for an until-settled campaign each method's episodes
    looked at."""
    counts = {f"`{md.name}`": md.s["episodes"] + md.s["failed_episodes"] for md in data}
    if not any(md.seq is not None for md in data):
        return episodes_text(counts, meta.get("episodes"))
    return "episodes per method until settled (section 2): " + ", ".join(f"{m} {n}" for m, n in counts.items())


def summary_line(meta, data, store_file, now):
    """The paragraph under the title: where the numbers come from, what was run, the verdicts."""
    sha = meta.get("scenario_sha256") or ""
    return (f"Generated {now} by `cilqg report` from the campaign store `{store_file}` alone (no re-simulation): "
            f"scenario `{meta.get('scenario_name', '?')}`" + (f" (sha256 `{sha[:12]}…`)" if sha else "")
            + f", p = {meta.get('p')}, {_episodes_phrase(meta, data)}, seed {meta.get('seed', '?')}"
            f" (all parameters: section {SECTIONS[-1].split('.')[0]}). "
            "Verdicts: " + "; ".join(f"`{md.name}` **{verdict_text(md.s)}**" for md in data) + ".")


# ============================================================================ 1. verdicts
def section_verdicts(doc, meta, data, scenario, rel):
    """The verdict table, the violation rate per step (the key plot), then how to read them."""
    doc.h(2, SECTIONS[0])
    p = float(meta["p"])
    target = 1.0 - p
    head = ("method", "episodes", "failed episodes", "episode any-violation rate [95% interval]",
            "time-average violation rate", "worst (constraint, step) pair: rate",
            "its upper 95% bound (uncorrected)", "its family-wise upper bound", "collision rate",
            "control-violation rate", "verdict", "stopping rule", "decided at episode", "under-sampled pairs")
    rows = []
    for md in data:
        s = md.s
        ev = s["episode_violation"]
        E = s["episodes"]
        sv = s["step_violation"]
        vd = s["verdict_detail"]
        worst = "—" if sv["worst_step"] is None else (f"{sv['worst_constraint']} @ k={sv['worst_step']}: "
                                                      f"{fmt_num(sv['max_rate'])}")
        rows.append((f"`{md.name}`", E, s["failed_episodes"],
                     fmt_rate(ev["violations"], E, ev["rate"], ev["lower95"], ev["upper95"],
                              weighted=(s.get("estimator") or {}).get("name") == "is"),
                     fmt_num(s["time_average_violation"]), worst, fmt_num(sv["max_rate_upper95"]),
                     (f"{fmt_num(vd['worst_upper'])} ({'anytime-valid, Bonferroni' if is_sequential(s) else 'Šidák'} "
                      f"over {vd['pairs']} pairs)" if vd["worst_upper"] is not None else "—"),
                     fmt_num(s["collision_rate"]), fmt_num(s["control_violation_rate"]), f"**{verdict_text(s)}**",
                     stopping_text(s), decided_text(s), undersampled_text(s)))
    doc.table(head, rows)
    doc.img(rel("violation"), "Per-step violation rate (max over constraints) with its 95% intervals and 1 − p")
    rules = {is_sequential(md.s) for md in data}
    text = f"Target: every (state constraint, step) pair is violated with probability at most 1 − p = {target:.4g}. "
    weighted = {(md.s.get("estimator") or {}).get("name") == "is" for md in data}
    if True in weighted:
        text += ("Estimator **importance sampling** (below): every number of this table is weighted, its intervals "
                 "and verdicts asymptotic, Šidák-corrected over the pairs like the crude ones. ")
    elif False in rules:
        text += ("Stopping rule **fixed n** (the episode count fixed in advance): **holds** when every pair's "
                 "Šidák-corrected one-sided upper bound (family-wise 95%) is ≤ the target; **violated** when some "
                 "pair's corrected lower bound is above it; else **inconclusive**. Intervals are exact "
                 "(Clopper–Pearson) 95%. ")
    if True in rules:
        text += ("Stopping rule **until settled** (episodes run in batches until the verdict settles, section 2): "
                 "the anytime-valid test of every pair, valid however the looks and the stopping were chosen; its "
                 "verdict, band and numbers are over the episodes it looked at. The per-step intervals of the plot "
                 "are fixed-n ones, descriptive only after optional stopping. ")
    doc.p(text + "Failed episodes are left out. Numbers: the same summaries (`montecarlo.results.stats.summarize`"
          + (", `montecarlo.results.sequential.prefix_summary`" if True in rules else "")
          + ") on the stored arrays as `cilqg validate --json`.")
    items = []
    for md in data:
        n, rate, lo, hi, upper = per_step_band(md.s)
        has = (n > 0) & np.isfinite(rate)
        if not np.any(has):
            none = NO_STATE_CONSTRAINTS if md.margins.shape[2] == 0 else "no steps recorded"
            items.append(f"`{md.name}`: {none}.")
            continue
        above = int(np.sum(has & (rate > target)))
        items.append(f"`{md.name}`: max per-step rate {np.nanmax(rate[has]):.4f}; {above} of {int(has.sum())} steps "
                     f"have an observed rate above 1 − p; smallest trials per step {int(n[has].min())}.")
    doc.ul(items)
    notes = []
    for md in data:
        ok = md.ok
        col = (md.a["collision"] & md.a["valid"])[ok].any(axis=1)
        viol = md.a["state_viol"][ok].any(axis=(1, 2))
        n = int(np.sum(col & ~viol))
        if n:
            notes.append(f"`{md.name}`: {n} of {int(col.sum())} colliding episodes never violated a state "
                         "constraint")
    if notes:
        sc = scenario
        geo = ""
        if sc is not None and sc.obstacles:
            half = 0.5 * float(np.hypot(sc.vehicle_length, sc.vehicle_width))
            etas = sorted({float(o.margin) for o in sc.obstacles})
            geo = (f" The state constraints keep the vehicle's reference point a margin η = "
                   f"{', '.join(f'{e:g}' for e in etas)} m from each polygon, while the collision check uses the "
                   f"{sc.vehicle_length:g} m × {sc.vehicle_width:g} m footprint (half-diagonal {half:.2f} m): "
                   "a margin below the footprint's extent lets the footprint touch an obstacle while every "
                   "constraint holds.")
        doc.p("**Collisions without a violation** — " + "; ".join(notes) + "." + geo)
    doc.p("Time-average violation rate: fraction of all recorded (episode, step) samples with any state constraint "
          "violated. Control-violation rate: the same for the four bounds on the applied (noisy) input, which "
          "the planner constrains only in probability.")


# ============================================================================ 2. the sequential test
def section_sequential(doc, data, state, tracks, rel):
    """The until-settled test look by look (its table and plot), or one line for a fixed-n campaign."""
    doc.h(2, SECTIONS[1])
    seq = [md for md in data if md.seq is not None]
    if not seq:
        doc.p("Not applicable: fixed n — every verdict comes from the episode count fixed in advance (section 1); "
              "`cilqg validate SCENARIO --until-settled` runs the anytime-valid test instead.")
        return
    rows = []
    for md in seq:
        tr = tracks[md.name]
        last = len(tr["n"]) - 1
        worst = tr["worst"][last]
        pair = "—" if worst is None else f"{worst[1]} @ k={worst[0]}"
        counts = ("—" if not np.isfinite(tr["rate"][last]) else
                  f"{int(tr['successes'][last])}/{int(tr['trials'][last])} = {tr['rate'][last]:.4f}")
        rows.append((f"`{md.name}`", f"{len(tr['n'])} (n = {', '.join(str(n) for n in tr['n'][:6])}"
                     + (", …" if len(tr["n"]) > 6 else "") + ")", f"**{verdict_text(md.s)}**", decided_text(md.s),
                     pair, counts, fmt_band((tr["lower"][last], tr["upper"][last]), 4)
                     if np.isfinite(tr["lower"][last]) else "—",
                     fmt_num(tr["log_m_plus"][last], 2), fmt_num(tr["min_log_m_minus"][last], 2),
                     undersampled_text(md.s)))
    doc.table(("method", "looks", "verdict", "decided at episode", "worst pair at the last look",
               "its violations / trials = rate", "its anytime-valid band", "its log M⁺",
               "min log M⁻ (decidable pairs)", "under-sampled pairs"), rows)
    doc.img(rel("sequential"), "Until-settled test per look: the worst pair's rate with its anytime-valid band "
                               "and 1 − p (top); log M⁺, min log M⁻ and the threshold log(m/α) (bottom)")
    a, b = state["prior"]
    doc.p(f"Test: {state['test']}. Each (constraint, step) pair's violation count is tested against 1 − p = "
          f"{float(state['theta0']):.4g} by two mixture martingales over a Beta({a:.3g}, {b:.3g}) prior: log M⁺ "
          "(evidence the rate is above the target) and log M⁻ (evidence it is below). With m = "
          f"{state['pairs']} pairs (every step of an episode times every constraint, fixed before any data) and "
          f"α = {state['alpha']:g}, the threshold is log(m/α) = {float(state['threshold']):.3f}: **violated** as "
          "soon as some pair's log M⁺ crosses it, **holds** once every decidable pair's log M⁻ has; by Ville's "
          "inequality the chance of a wrong verdict is at most α however many looks were taken. A pair needs at least "
          f"{state.get('min_trials')} trials to show holds; under-sampled pairs could not reach that within the "
          f"budget of {state.get('max_episodes')} episodes at the rate their step is reached. Looks every "
          f"{state.get('batch')} episodes, in episode-index order. The band is the set of rates neither martingale "
          "rejects (a confidence sequence: valid at every look at once); the worst pair may change from look to "
          "look. Numbers: the stored history of each look (`sequential` in the run metadata), the bands recomputed "
          "from the stored episodes.")
    notes = [f"`{md.name}`: fixed n (not part of the until-settled test)" for md in data if md.seq is None]
    notes += [f"`{md.name}`: {counted(md.unlooked, 'stored episode')} after the last look "
              f"{'is' if md.unlooked == 1 else 'are'} left out of this report" for md in seq if md.unlooked]
    if notes:
        doc.ul(notes)


# ============================================================================ 3-8. the evidence
def section_fan(doc, data, scenario, rel):
    """The trajectory fan and the episodes' progress along the reference."""
    doc.h(2, SECTIONS[2])
    doc.img(rel("fan"), "True closed-loop paths over the obstacles; violating episodes in red")
    note = ("Every violating episode is drawn (red, on top) up to "
            f"{MAX_FAN_PATHS} per method; the rest of the {MAX_FAN_PATHS} are a uniform sample of the others.")
    if scenario is None:
        note += " The stored scenario text could not be loaded: obstacles and reference are not drawn."
    doc.p(note)
    if scenario is None:
        return
    ref = scenario.reference
    s0 = ref.project(np.asarray(scenario.initial_mean[:2], float))
    s_obs = max((ref.project(np.asarray(v, float)) for o in scenario.obstacles for v in o.vertices), default=None)
    rows = []
    for md in data:
        prog, speed = progress(md, ref, scenario.initial_mean[:2])
        if not prog.size:
            rows.append((f"`{md.name}`", 0, "—", "—", "—", "—"))
            continue
        passed = f"{np.mean(prog > s_obs - s0):.3f}" if s_obs is not None else "—"
        rows.append((f"`{md.name}`", prog.size, f"{np.percentile(prog, 5):.1f} / {np.median(prog):.1f} / "
                     f"{prog.max():.1f}", passed, f"{np.median(speed):.2f}", f"{np.mean(speed < 0.1):.3f}"))
    doc.p("Progress: distance travelled along the reference by the end of the episode — a method that stops "
          "before the obstacles satisfies its constraints trivially.")
    doc.table(("method", "episodes", "progress p5 / median / max [m]", "fraction past the last static obstacle",
               "median final speed [m/s]", "fraction stopped (final speed < 0.1 m/s)"), rows)


def section_nees(doc, data, rel):
    """NEES per step and the overall mean against its band."""
    doc.h(2, SECTIONS[3])
    doc.img(rel("nees"), "Mean NEES per step with its chi-square 95% band")
    rows = []
    for md in data:
        ne = md.s["nees"]
        mean, band = ne["mean"], ne["band95"]
        flag = "—"
        if mean is not None and band is not None:
            flag = ("inside" if band[0] <= mean <= band[1] else
                    "above (estimate over-confident)" if mean > band[1] else "below (estimate under-confident)")
        rows.append((f"`{md.name}`", md.s["episodes"], fmt_num(mean, 3), fmt_band(band, 3), flag))
    doc.table(("method", "episodes", "mean NEES (all steps)", "95% band (χ², 4 dof, runs = episodes)",
               "mean vs band"), rows)
    doc.p("NEES = (x − x̂)ᵀ P⁻¹ (x − x̂) of the true state x under the EKF's estimate x̂, P; its mean over "
          "`runs` episodes at a step lies in the band with 95% probability if the filter is consistent "
          "(`stats.nees_band(4, runs)`). The band of the overall mean (table) uses runs = episodes and "
          "ignores the correlation over steps, so it is a rough check.")


def section_solve(doc, meta, data, rel):
    """Solve-time percentiles, cold starts, outliers and the paper's Table I value."""
    doc.h(2, SECTIONS[4])
    doc.img(rel("solve"), "Solve time per replan")
    paper = PAPER_TABLE_I.get(meta.get("scenario_name"))
    rows = []
    for md in data:
        sm = md.s["solve_ms"]
        n = int(solve_values(md).size)
        ref = f"{paper[0]:.2f} ± {paper[1]:.2f}" if (paper is not None and md.name == "cilqg") else "—"
        cold = cold_solves(md)
        cold_txt = (f"{np.median(cold):.3f} ({cold.mean():.3f} ± {cold.std(ddof=1) if cold.size > 1 else 0.0:.3f})"
                    if cold.size else "—")
        rows.append((f"`{md.name}`", n, *(fmt_num(sm[q], 3) for q in ("p50", "p95", "p99", "max", "mean")),
                     cold_txt, ref))
    doc.table(("method", "replans", "p50 [ms]", "p95 [ms]", "p99 [ms]", "max [ms]", "mean [ms]",
               "first replan of each episode (cold start): median (mean ± std) [ms]",
               "paper Table I mean ± std [ms]"), rows)
    outliers = []
    for md in data:
        sm = md.s["solve_ms"]
        if sm["max"] is None or sm["p99"] is None or sm["max"] <= 50.0 * max(sm["p99"], 1e-9):
            continue
        sel = md.ok[:, None] & md.a["valid"] & np.isfinite(md.a["solve_ms"])
        x = np.where(sel, md.a["solve_ms"], -np.inf)
        e, k = np.unravel_index(int(np.argmax(x)), x.shape)
        first = k == int(np.nonzero(md.a["valid"][e])[0][0])
        outliers.append(f"`{md.name}` episode {int(md.a['index'][e])} step {k}: {sm['max']:.0f} ms, "
                        f"{sm['max'] / sm['p99']:.0f}× its p99"
                        + (" (the episode's first, cold replan)" if first else ""))
    if outliers:
        doc.p("**Outliers** — " + "; ".join(outliers) + ". A first replan this slow is most likely kernel loading "
              "or compilation in a fresh worker process (a solve time, not a planner property); the mean and max "
              "above include it, the percentiles hardly.")
    doc.p(timed_with_text(meta))
    if paper is not None:
        doc.p(f"The paper's Table I value for `{meta.get('scenario_name')}` is CILQG in C++ on a 3.1 GHz i9-9900 "
              "(another machine), for cold solves from the initial belief; the campaign's replans are Python/numba, "
              "warm-started from the previous plan, on the machine of section "
              f"{SECTIONS[-1].split('.')[0]} — compare orders of magnitude only.")
    else:
        doc.p(f"The paper's Table I has no value for scenario `{meta.get('scenario_name')}` "
              f"(it lists {', '.join(PAPER_TABLE_I)}).")


def section_iterations(doc, data, rel):
    """Inner/outer iterations per replan and the planner status counts."""
    doc.h(2, SECTIONS[5])
    doc.img(rel("iterations"), "Inner and outer iterations per replan")
    rows, statuses = [], []
    names = []
    for md in data:
        sel = md.ok[:, None] & md.a["valid"]
        st = md.a["status"][sel]
        for v in st:
            if v not in names:
                names.append(v)
    for md in data:
        sel = md.ok[:, None] & md.a["valid"]
        inner, outer = md.a["inner_iterations"][sel], md.a["outer_iterations"][sel]
        if inner.size:
            rows.append((f"`{md.name}`", inner.size, f"{inner.mean():.2f}", int(np.percentile(inner, 50)),
                         int(np.ceil(np.percentile(inner, 95))), int(inner.max()), f"{outer.mean():.2f}",
                         int(np.percentile(outer, 50)), int(outer.max())))
        else:
            rows.append((f"`{md.name}`", 0) + ("—",) * 7)
        st = md.a["status"][sel]
        stopped = md.a["blocked_by"][sel] != ""
        slack = md.a["relaxation"][sel][st == "recovered"]
        slack = slack[np.isfinite(slack)]
        starts = start_mix(md.a["start"][sel])
        statuses.append([f"`{md.name}`"] + [f"{int(np.sum(st == v))} ({np.mean(st == v):.1%})" if st.size else "—"
                                            for v in names]
                        + [f"{int(stopped.sum())} ({stopped.mean():.1%})" if st.size else "—",
                           f"{np.median(slack):.3f} / {np.percentile(slack, 95):.3f}" if slack.size else "—",
                           " / ".join("—" if v is None else f"{v:.1%}" for v in starts.values())])
    doc.table(("method", "replans", "inner mean", "inner p50", "inner p95", "inner max", "outer mean", "outer p50",
               "outer max"), rows)
    doc.p("Planner status of the replans (`fallback`: the plan was not finite or the planner raised, and the "
          "previous plan shifted by one step was applied), and the replans whose plan does not get past an "
          "obstacle the reference passes within the horizon, whatever their status (`Plan.blocked_by`). "
          "`recovered` (CILQG-CL, notes N30): no plan met every chance constraint from the belief, and the plan "
          "applied is the optimum within the least relaxation of the ones it could not meet; its relaxation "
          "(largest slack) in metres. Where the plans applied come from: the warm start (the previous plan shifted), "
          "or the cold starts that replaced it when its run ended infeasible, at `max_iterations` or before an "
          "obstacle (zero controls, the braking sequence, a detour; notes N25, N26, N29):")
    doc.table(["method"] + [f"`{v}`" for v in names] + ["stops before an obstacle",
                                                         "recovered: relaxation p50 / p95 [m]",
                                                         "plan from " + " / ".join(PLAN_STARTS)], statuses)


def section_calibration(doc, data, cals, p, rel, risks=None, names=(), by_replan=None):
    """Calibration of the one-step position prediction (`montecarlo.reporting.derived.calibration`), and
    the violations the plans expected against those observed (`derived.predicted_risk`), also by the
    status of the replan that led to the step (`derived.risk_by_replan`)."""
    doc.h(2, SECTIONS[6])
    doc.img(rel("calibration"), "Normalized squared one-step prediction residual and its distribution")
    doc.p("At each step k the plan made at step k − 1 predicts the position as N(pred_mean_k, P_k) (its mean "
          "and belief covariance one step ahead). With r = true_position_k − pred_mean_k, rᵀP⁻¹r follows "
          "χ²(2 dof) with mean 2 if the prediction is calibrated. Ratio along/across: mean r² along (across) the "
          "true heading over the mean predicted variance in that direction (1 if calibrated; > 1: the planner "
          "under-estimates the spread it plans with).")
    rows = []
    for md in data:
        c = cals[md.name]
        if c["n"] == 0:
            rows.append((f"`{md.name}`", 0, "— (no predicted covariance)", "—", "—", "—", "—", "—", "—"))
            continue
        al, ac = c["along"], c["across"]
        band = nees_band(2, c["n"])
        rows.append((f"`{md.name}`", c["n"], f"{c['mean']:.3f}", fmt_band(band, 3),
                     f"{np.mean(c['d2'] > chi2.ppf(p, 2)):.4f}",
                     f"{al['ratio']:.2f}" if al["ratio"] is not None else "—",
                     f"{ac['ratio']:.2f}" if ac["ratio"] is not None else "—",
                     f"{al['bias']:+.3f} / {ac['bias']:+.3f}",
                     f"{al['rms_emp']:.3f} / {al['rms_pred']:.3f} ; {ac['rms_emp']:.3f} / {ac['rms_pred']:.3f}"))
    doc.table(("method", "predictions", "mean rᵀP⁻¹r", "95% band (χ², 2 dof)", f"fraction outside the p = {p:g} "
               f"ellipse (calibrated: {1.0 - p:.3g})", "variance ratio along", "variance ratio across",
               "bias along / across [m]",
               "RMS residual / predicted std [m]: along ; across"), rows)
    doc.p("The per-step band in the plot uses the smallest number of predictions per step over the methods drawn. "
          "The band of the overall mean treats all predictions as independent, which they are not within an "
          "episode — read it as a rough guide.")
    rows = []
    for md in data:
        for i, r in (risks or {}).get(md.name, {}).items():
            k = int(np.nanargmax(np.where(r["trials"] >= 0.5 * r["trials"].max(), r["observed_rate"], -1.0)))
            ratio = f"{r['observed'] / r['predicted']:.2f}" if r["predicted"] > 0 else "—"
            rows.append((f"`{md.name}`", names[i] if i < len(names) else f"obstacle{i}", r["observed"],
                         f"{r['predicted']:.1f}", ratio, k,
                         f"{r['observed_rate'][k]:.4f} / {r['predicted_rate'][k]:.4f}"))
    if rows:
        doc.p("The violations the plans expected: the plan made at step k − 1 expects the margin of a static "
              "obstacle violated at k with probability Φ((margin − φ(pred_mean_k)) / σ_k), φ the signed distance "
              "linearized at the predicted position and σ_k² its variance under P_k. Summed over the steps, "
              "against the violations observed: a ratio near 1 means the plans account for their risk rightly "
              "(the rate they run at is the one they plan for), above 1 that they plan with an over-confident "
              "belief. The step shown is the most violated one among those that at least half the episodes reach. "
              "Violations cluster within an episode (a vehicle near a margin stays near it), so over a few hundred "
              "episodes the ratio varies far more than a Poisson count would.")
        doc.table(("method", "constraint", "violations observed", "expected by the plans", "observed / expected",
                   "step k", "rate at k: observed / expected"), rows)
    doc.img(rel("by_replan"), "Violated steps per step, by the status of the replan that led to them")
    rows = []
    for md in data:  # a method whose plans expect nothing (CILQR: no belief) has its steps and violations only
        by = (by_replan or {}).get(md.name) or {
            name: {"steps": v["steps"], "observed": v["violated"], "predicted": None}
            for name, v in (md.s.get("violations_by_replan") or {}).items() if v["steps"]}
        steps, seen = sum(v["steps"] for v in by.values()), sum(v["observed"] for v in by.values())
        rows += [(f"`{md.name}`", f"`{name}`", f"{v['steps']} ({v['steps'] / steps:.1%})", v["observed"],
                  "—" if v["predicted"] is None else f"{v['predicted']:.1f}",
                  f"{v['observed'] / v['predicted']:.2f}" if v["predicted"] else "—",
                  f"{v['observed'] / seen:.1%}" if seen else "—") for name, v in by.items()]
    if rows:
        doc.p("The same by the status of the replan whose control led to the step: the steps after replans that "
              "met their chance constraints (`converged`) against those after replans that could not (`infeasible`; "
              "`recovered`, within a relaxation). The promise holds after a replan whose plan meets its constraints "
              "and whose belief is right; the share of the violations that follow the others is what their "
              "infeasibility costs.")
        doc.table(("method", "replan status", "steps", "violations observed", "expected by the plans",
                   "observed / expected", "share of the violations"), rows)


def section_worst(doc, run_dir, meta, data, worst, shots, rel):
    """The worst episodes, their recordings and viewer pictures, and how to re-run them."""
    doc.h(2, SECTIONS[7])
    doc.img(rel("worst"), "State margin over time of the worst episodes")
    names = constraint_names(meta, data[0].a["state_viol"].shape[2])
    rows = []
    for md in data:
        rowmap = {int(r["idx"]): r for r in md.rows}
        for e, value, k, c in worst[md.name]:
            idx = int(md.a["index"][e])
            r = rowmap.get(idx, {})
            files = ", ".join(f"`{r[f]}`" for f in ("rrd", "mcap") if r.get(f)) or "not recorded"
            rows.append((f"`{md.name}`", idx, f"{value:+.3f}", k, names[c] if 0 <= c < len(names) else "—",
                         int(md.a["state_viol"][e].any(axis=1).sum()), "yes" if r.get("any_collision") else "no",
                         files))
    doc.table(("method", "episode", "max state margin [m] (> 0 violated)", "at step k", "constraint",
               "steps violated", "collision", "recordings"), rows)
    for md in data:
        for item in shots.get(md.name, []):
            if item[0] == "png":
                _, idx, relpng, at = item
                doc.img(relpng, f"{md.label} episode {idx}: the Rerun viewer's picture of its recording at its "
                                f"worst step ({at})")
            else:
                _, idx, line = item
                doc.p(line)
    seed = meta.get("seed", "SEED")
    src = meta.get("scenario_source") or meta.get("scenario_name") or "SCENARIO"
    doc.p(f"Re-run an episode with its recordings: `cilqg record {src} --method METHOD --episode I --seed {seed} "
          f"--out DIR`; open a recording: `cilqg replay {run_dir} --method METHOD --episode I`.")


# ============================================================================ 9. run parameters
def _machine(m):
    """The stored machine description as one line."""
    if isinstance(m, dict):
        return ", ".join(f"{k} {v}" for k, v in m.items())
    return "—" if m is None else str(m)


def _argv(argv):
    """The stored command line as one shell-quoted line."""
    if isinstance(argv, (list, tuple)):
        return shlex.join(str(a) for a in argv)
    return "—" if argv is None else str(argv)


def _episodes_row(meta, data):
    """Requested (fixed n) or looked at (until settled) and stored episodes per method."""
    counts = [len(md.rows) + md.unlooked for md in data]
    stored = "stored: " + ", ".join(f"{md.name} {n}" for md, n in zip(data, counts))
    if not any(md.seq is not None for md in data):
        uneven = any(n != meta.get("episodes") for n in counts)
        return f"{'at most ' if uneven else ''}{meta.get('episodes', '—')} requested; {stored}"
    return ("looked at by the until-settled test: " + ", ".join(f"{md.name} {len(md.rows)}" for md in data
                                                                if md.seq is not None) + f"; {stored}")


def _stopping_row(data, state):
    """The stopping rule and, until settled, its fixed parameters."""
    if state is None or not any(md.seq is not None for md in data):
        return "fixed n (the episode count fixed in advance; Clopper–Pearson, Šidák-corrected)"
    return (f"until settled (`--until-settled`): batches of {state.get('batch')}, budget {state.get('max_episodes')} "
            f"episodes per method, α = {state['alpha']:g}, m = {state['pairs']} pairs, threshold log(m/α) = "
            f"{float(state['threshold']):.3f}, prior Beta({state['prior'][0]:.3g}, {state['prior'][1]:.3g}), "
            f"n_min = {state.get('min_trials')}")


def section_params(doc, meta, data, store_file, run_dir):
    """Everything needed to reproduce the campaign, and the stored scenario text folded away."""
    doc.h(2, SECTIONS[8])
    text = meta.get("scenario_text") or ""
    sha = meta.get("scenario_sha256")
    check = ""
    if text and sha:
        ok = hashlib.sha256(text.encode("utf-8")).hexdigest() == sha
        check = " (matches the stored scenario text)" if ok else " (**does not match the stored scenario text**)"
    p = meta.get("p")
    rows = [
        ("scenario", f"`{meta.get('scenario_name', '—')}`"),
        ("scenario file", f"`{meta.get('scenario_source', '—')}` (its text is stored in the campaign, "
                          "folded below)"),
        ("scenario sha256", f"`{sha or '—'}`{check}"),
        ("seed", meta.get("seed", "—")),
        ("package version", meta.get("package_version", "—")),
        ("methods", ", ".join(f"`{md.name}`" for md in data)),
        ("episodes per method", _episodes_row(meta, data)),
        ("stopping rule", _stopping_row(data, sequential_state(meta))),
        ("p (chance level)", f"{p} (target violation probability 1 − p = {1.0 - float(p):.4g} per step and "
                             "constraint)"
         if p is not None else "—"),
        ("horizon N", meta.get("horizon", "—")),
        ("dt [s]", meta.get("dt", "—")),
        ("state constraints", ", ".join(constraint_names(meta, data[0].a["state_viol"].shape[2])) or "—"),
        ("recording policy (--log)", meta.get("log_policy", "—")),
        ("workers at once (run / each resume)", worker_text(worker_counts(meta)).replace("?", "not recorded")),
        ("machine", _machine(meta.get("machine"))),
        ("created", meta.get("created", "—")),
        ("command line", f"`{_argv(meta.get('argv'))}`"),
    ]
    for r in meta.get("resumes") or []:
        policy = r.get("log_policy")
        other = f" (recording policy {policy})" if policy and policy != meta.get("log_policy") else ""
        rows.append(("resumed", f"{r.get('time', '—')}: `{_argv(r.get('argv'))}`{other}"))
    rows.append(("store", f"`{store_file}`"))
    doc.table(("parameter", "value"), rows)
    count = ("--until-settled --batch B --max-episodes N" if any(md.seq is not None for md in data)
             else "--episodes N")
    doc.p(f"To reproduce: run the command line above (or `cilqg validate SCENARIO.toml --seed SEED {count} "
          "--methods ...` with the stored scenario text below); episode `i` meets the noise of `(seed, i)` "
          "whatever the method, the worker count or interruptions.")
    if text:
        doc.details(f"Stored scenario text ({meta.get('scenario_source') or meta.get('scenario_name', 'scenario')}, "
                    f"{len(text.splitlines())} lines)", text)
