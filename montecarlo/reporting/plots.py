"""The report's per-step and distribution plots (one PNG each, one panel per method where it applies).

* `plot_violation`: violation rate per step (max over constraints) with its two-sided 95%
  Clopper-Pearson interval, the Šidák-corrected upper bound and the target ``1 - p``;
* `plot_by_replan`: the rate of violated steps per step, stacked by the status of the replan that
  led to each (`montecarlo.results.stats.violations_by_replan` step by step);
* `plot_nees`: mean NEES per step against the chi-square (4 dof) 95% band of the mean;
* `plot_solve`: solve-time histogram (log scale) with the paper's Table I value;
* `plot_iterations`: inner and outer iterations per replan;
* `plot_calibration`: the one-step prediction's normalized squared residual and its tail;
* `plot_worst`: the state margin over time of the worst episodes.

The trajectory fan is `montecarlo.reporting.fan`.  matplotlib is imported inside the functions.
"""
import numpy as np
from scipy.stats import chi2

from ..results.stats import NO_STATE_CONSTRAINTS, clopper_pearson, nees_band, statuses_seen
from ..words import counted
from .derived import per_step_band, solve_values
from .document import fmt_band, fmt_num
from .style import RC, TARGET_COLOR, VIOLATION_COLOR, pyplot, save_png

__all__ = ["plot_violation", "plot_by_replan", "plot_nees", "plot_solve", "plot_iterations", "plot_calibration", "plot_worst", "DPI"]

DPI = 130


def step_times(K, dt):
    """``(K,)`` times ``k dt`` of the steps ``k = 0..K-1``."""
    return np.arange(K) * float(dt)


def _grid(plt, n, panel_w=6.0, panel_h=3.4, sharex=True, sharey=True):
    """A figure with ``n`` panels, two per row (one when ``n = 1``); the unused slot hidden."""
    cols = 1 if n == 1 else 2
    rows = int(np.ceil(n / cols))
    fig, axes = plt.subplots(rows, cols, figsize=(panel_w * cols, panel_h * rows + 0.6), squeeze=False,
                             sharex=sharex, sharey=sharey, layout="constrained")
    flat = list(axes.ravel())
    for ax in flat[n:]:
        ax.set_visible(False)
    return fig, flat[:n]


def _legend_below(ax, handles=None, ncol=2):
    """The panel's legend under its x axis (``handles``: default, the labelled artists): inside the
    axes it covered the data (interval bands and bounds reach the top wherever few episodes reach a
    step; a worst episode's curve crosses g = 0 wherever the legend sits)."""
    handles = handles if handles is not None else ax.get_legend_handles_labels()[0]
    ax.legend(handles=handles, loc="upper center", bbox_to_anchor=(0.5, -0.2), ncol=ncol, fontsize=7.5,
              frameon=False)


def _episodes_reaching(ax, t, n):
    """The number of episodes reaching each step on a right axis; its legend handle."""
    from matplotlib.lines import Line2D
    tw = ax.twinx()
    tw.step(t, n, where="mid", color="0.5", lw=1.0, ls=(0, (1, 1)))
    tw.set_ylim(0.0, n.max() * 1.08)
    tw.set_ylabel("episodes reaching step k [-]", color="0.4")
    tw.tick_params(axis="y", colors="0.4")
    tw.grid(False)
    return Line2D([], [], color="0.5", lw=1.0, ls=(0, (1, 1)), label="episodes reaching step k (right axis)")


def _empty_note(ax, md):
    """Say so in the panel when the method has no successful episode, or no state constraint."""
    note = (f"no successful episode ({len(md.ok)} failed)" if not md.ok.any() else
            NO_STATE_CONSTRAINTS if md.margins.shape[2] == 0 else None)
    if note:
        ax.text(0.5, 0.5, note, ha="center", va="center", transform=ax.transAxes, color="0.3")


def plot_violation(data, p, dt, path):
    """Violation rate per step (max over constraints), its 95% intervals, the Šidák bound and 1 - p."""
    plt = pyplot()
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch
    target = 1.0 - p
    with plt.rc_context(RC):
        fig, axes = _grid(plt, len(data), panel_h=4.4, sharey=False)
        for md, ax in zip(data, axes):
            n, rate, lo, hi, upper = per_step_band(md.s)
            t = step_times(len(n), dt)
            has = (n > 0) & np.isfinite(rate)
            ax.fill_between(t[has], lo[has], hi[has], color=md.color, alpha=0.22, lw=0, step="mid")
            ax.step(t[has], upper[has], where="mid", color=md.color, ls="--", lw=1.1)
            ax.step(t[has], rate[has], where="mid", color=md.color, lw=1.8)
            ax.axhline(target, color=TARGET_COLOR, lw=1.6, ls=":")
            vd = md.s["verdict_detail"]
            sv = md.s["step_violation"]
            worst = ""
            if sv["worst_step"] is not None and sv["max_rate"]:
                k = sv["worst_step"]
                ax.plot([k * dt], [sv["max_rate"]], "o", color="k", ms=4, zorder=5)
                worst = f"; worst pair {sv['worst_constraint']} @ k={k}: {sv['max_rate']:.3f}"
            ax.set_title(f"{md.label}: {md.s['verdict'] or 'no verdict'} ({md.s['episodes']} episodes{worst})")
            ax.set_xlabel("time t = k·dt [s]")
            ax.set_ylabel("violation rate [-]")
            ymax = 2.0 * target
            if np.any(has):
                # scale to the steps most episodes reach; the few long episodes' wide bands may clip
                dense = has & (n >= 0.25 * n.max())
                ymax = max(ymax, float(np.nanmax(hi[dense])), float(np.nanmax(upper[dense])))
            ax.set_ylim(0.0, min(1.0, ymax) * 1.1)
            extra = [_episodes_reaching(ax, t[has], n[has])] if np.any(has) else []
            handles = [
                Line2D([], [], color=md.color, lw=1.8, label="observed rate, max over constraints"),
                Patch(fc=md.color, alpha=0.22, label="two-sided 95% interval (Clopper–Pearson)"),
                Line2D([], [], color=md.color, lw=1.1, ls="--",
                       label=f"one-sided upper bound, Šidák over {vd['pairs']} pairs"),
                Line2D([], [], color=TARGET_COLOR, lw=1.6, ls=":", label=f"target 1 − p = {target:.3g}"),
            ]
            if worst:
                handles.append(Line2D([], [], color="k", marker="o", ls="", ms=4,
                                      label="worst (constraint, step) pair"))
            _legend_below(ax, handles + extra)
            ax.tick_params(labelbottom=True)
            _empty_note(ax, md)
        fig.suptitle("State-constraint violation rate per closed-loop step (true state; y-axes differ per panel)")
        return save_png(fig, path, DPI)


#: The colour of each replan status in `plot_by_replan`.
STATUS_COLORS = {"converged": "#2e8b57", "infeasible": "#d62728", "recovered": "#ff8c00",
                 "max_iterations": "#8e44ad", "fallback": "0.4"}


def by_replan_per_step(md):
    """``(trials (K,), {status: (K,) violated steps})``: per step, the ok episodes that reach it and
    those whose true state there violates a state constraint, by the status of the replan that led
    to the step (`REPLAN_STATUSES` order, then any other status seen)."""
    sel = md.ok[:, None] & md.a["valid"]
    hit = sel & md.a["state_viol"].any(axis=2)
    status = md.a["status"]
    return sel.sum(axis=0), {s: (hit & (status == s)).sum(axis=0) for s in statuses_seen(status[sel].tolist())}


def plot_by_replan(data, p, dt, path):
    """The rate of violated steps per step, stacked by the status of the replan that led to each."""
    plt = pyplot()
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch
    with plt.rc_context(RC):
        fig, axes = _grid(plt, len(data), panel_h=4.4, sharey=False)
        for md, ax in zip(data, axes):
            trials, counts = by_replan_per_step(md)
            has = trials > 0
            t = step_times(len(trials), dt)
            below, handles = np.zeros(len(trials)), []
            for name, c in counts.items():
                rate = np.where(has, c / np.maximum(trials, 1), 0.0)
                color = STATUS_COLORS.get(name, "0.7")
                ax.fill_between(t, below, below + rate, step="mid", color=color, alpha=0.8, lw=0)
                below += rate
                handles.append(Patch(fc=color, alpha=0.8, label=f"after `{name}` replans: {int(c.sum())} steps"))
            ax.axhline(1.0 - p, color=TARGET_COLOR, lw=1.4, ls=":")
            handles.append(Line2D([], [], color=TARGET_COLOR, lw=1.4, ls=":", label=f"1 − p = {1.0 - p:.3g} (per constraint)"))
            # scale to the steps most episodes reach; the few long episodes' rates may clip
            dense = has & (trials >= 0.25 * max(int(trials.max()), 1))
            top = float(below[dense].max()) if dense.any() else 0.0
            ax.set_ylim(0.0, max(top, 2.0 * (1.0 - p)) * 1.1)
            if np.any(has):
                handles.append(_episodes_reaching(ax, t[has], trials[has]))
            ax.set_title(f"{md.label} ({md.s['episodes']} episodes)")
            ax.set_xlabel("time t = k·dt [s]")
            ax.set_ylabel("violated steps / episodes reaching k [-]")
            _legend_below(ax, handles)
            ax.tick_params(labelbottom=True)
            _empty_note(ax, md)
        fig.suptitle("Violated steps, by the status of the replan that led to them")
        return save_png(fig, path, DPI)


def plot_nees(data, dt, path):
    """Mean NEES per step against the chi-square (4 dof) 95% band of the mean."""
    plt = pyplot()
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch
    with plt.rc_context(RC):
        fig, axes = _grid(plt, len(data))
        vals = []
        for md in data:
            vals += [v for v in md.s["per_step"]["nees_mean"] if v is not None]
        logy = bool(vals) and min(vals) > 0 and max(vals) / max(min(vals), 1e-12) > 8
        for md, ax in zip(data, axes):
            ps = md.s["per_step"]
            n = np.array(ps["trials"], int)
            m = np.array([np.nan if v is None else v for v in ps["nees_mean"]], float)
            t = step_times(len(n), dt)
            has = (n > 0) & np.isfinite(m)
            band = np.array([nees_band(4, int(k)) if k > 0 else (np.nan, np.nan) for k in n])
            if np.any(has):
                ax.fill_between(t[has], band[has, 0], band[has, 1], color="0.6", alpha=0.35, lw=0)
                ax.plot(t[has], m[has], color=md.color, lw=1.8, marker="o", ms=2.5)
            ax.axhline(4.0, color="k", lw=1.0, ls=":")
            mean = md.s["nees"]["mean"]
            bd = md.s["nees"]["band95"]
            inside = int(np.sum(has & (m >= band[:, 0]) & (m <= band[:, 1])))
            ax.set_title(f"{md.label}: mean NEES {fmt_num(mean, 2)} (band {fmt_band(bd)}); "
                         f"{inside}/{int(has.sum())} steps in band")
            ax.set_xlabel("time t = k·dt [s]")
            ax.set_ylabel("mean NEES over episodes [-]")
            if logy:
                ax.set_yscale("log")
            ax.legend(handles=[Line2D([], [], color=md.color, lw=1.8, marker="o", ms=2.5, label="mean NEES at step k"),
                               Patch(fc="0.6", alpha=0.35, label="95% band of the mean, χ²(4 dof)"),
                               Line2D([], [], color="k", lw=1.0, ls=":", label="expected value 4")],
                      loc="best")
            ax.tick_params(labelbottom=True)
            _empty_note(ax, md)
        fig.suptitle("EKF consistency: NEES of the true state under the estimate (4 states)")
        return save_png(fig, path, DPI)


def plot_solve(data, paper, path):
    """Histogram of the solve times per replan (log scale), with the paper's Table I value if any."""
    plt = pyplot()
    with plt.rc_context(RC):
        fig, ax = plt.subplots(figsize=(9.0, 4.2 + 0.25 * (len(data) + 1)), layout="constrained")
        allv = np.concatenate([solve_values(md) for md in data] + [np.zeros(0)])
        allv = allv[allv > 0]
        cut_note = ""
        if allv.size:
            lo, hi = allv.min(), allv.max()
            cap = 5.0 * float(np.percentile(allv, 99.9))
            if hi > cap:   # a few extreme outliers (e.g. kernel compilation) would squash the histogram
                n_out = int(np.sum(allv > cap))
                hi = cap
                cut_note = f"; {counted(n_out, 'replan')} above {cap:.0f} ms not shown"
            if paper is not None:
                lo, hi = min(lo, paper[0]), max(hi, paper[0])
            bins = np.logspace(np.log10(lo * 0.9), np.log10(hi * 1.1), 45)
            for md in data:
                v = solve_values(md)
                v = v[v > 0]
                if v.size:
                    w = np.full(v.size, 1.0 / v.size)
                    ax.hist(v, bins=bins, weights=w, histtype="step", lw=1.8, color=md.color,
                            label=f"{md.label}: median {np.median(v):.2f} ms, p99 {np.percentile(v, 99):.2f} ms, "
                                  f"max {v.max():.2f} ms")
            ax.set_xscale("log")
        if paper is not None:
            ax.axvline(paper[0], color="k", ls="--", lw=1.2,
                       label=f"paper Table I, CILQG: {paper[0]:.2f} ± {paper[1]:.2f} ms (C++, other machine, cold)")
        ax.set_xlabel(f"solve time per replan [ms] (log scale{cut_note})")
        ax.set_ylabel("fraction of replans [-]")
        ax.set_title("Solve time of every closed-loop replan (warm-started)")
        _legend_below(ax, ncol=1)
        return save_png(fig, path, DPI)


def plot_iterations(data, path):
    """Histograms of the inner and outer iterations per replan."""
    plt = pyplot()
    with plt.rc_context(RC):
        fig, axes = plt.subplots(1, 2, figsize=(11.0, 4.0), layout="constrained")
        for ax, key, what in ((axes[0], "inner_iterations", "inner (iLQR) iterations per replan, all outer loops"),
                              (axes[1], "outer_iterations", "outer (barrier) iterations per replan")):
            vmax, vcut = 1, 1
            for md in data:
                sel = md.ok[:, None] & md.a["valid"]
                if sel.any():
                    vmax = max(vmax, int(md.a[key][sel].max()))
                    vcut = max(vcut, int(np.ceil(np.percentile(md.a[key][sel], 99.5))))
            bins = np.arange(-0.5, vmax + 1.5, 1.0)
            for md in data:
                sel = md.ok[:, None] & md.a["valid"]
                v = md.a[key][sel]
                if v.size:
                    ax.hist(v, bins=bins, weights=np.full(v.size, 1.0 / v.size), histtype="step", lw=1.8,
                            color=md.color, label=f"{md.label}: mean {v.mean():.1f}, max {v.max()}")
            cut = vcut + 2 < vmax
            ax.set_xlim(-0.7, (vcut + 1.5) if cut else (vmax + 0.7))
            ax.set_xlabel(what + " [-]" + ("\n(x-axis cut at the 99.5th percentile; the max is in the legend)"
                                          if cut else ""))
            ax.set_ylabel("fraction of replans [-]")
            ax.legend(loc="upper right")
        axes[0].set_title("Inner iterations")
        axes[1].set_title("Outer iterations")
        fig.suptitle("Planner iterations per closed-loop replan")
        return save_png(fig, path, DPI)


def plot_calibration(data, cals, dt, p, path):
    """The one-step prediction's mean normalized squared residual per step, and its tail calibration."""
    plt = pyplot()
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch
    with plt.rc_context(RC):
        fig, axes = plt.subplots(1, 2, figsize=(12.0, 5.6), layout="constrained")
        ax = axes[0]
        drawn = [md for md in data if cals[md.name]["n"] > 0]
        nmin = None
        K = max((len(cals[md.name]["per_step_n"]) for md in drawn), default=0)
        vals = [2.0]
        if drawn and K:
            nk = np.min([np.pad(cals[md.name]["per_step_n"], (0, K - len(cals[md.name]["per_step_n"])))
                         for md in drawn], axis=0)
            t = step_times(K, dt)
            has = nk > 0
            band = np.array([nees_band(2, int(n)) if n > 0 else (np.nan, np.nan) for n in nk])
            ax.fill_between(t[has], band[has, 0], band[has, 1], color="0.6", alpha=0.35, lw=0)
            nmin = int(nk[has].min()) if has.any() else None
            vals += list(band[has].ravel())
        handles = []
        for md in drawn:
            c = cals[md.name]
            m, n = c["per_step_mean"], c["per_step_n"]
            t = step_times(len(n), dt)
            h = n > 0
            ax.plot(t[h], m[h], color=md.color, lw=1.8, marker="o", ms=2.5)
            vals += list(m[h])
            handles.append(Line2D([], [], color=md.color, lw=1.8, marker="o", ms=2.5,
                                  label=f"{md.label}: overall mean {c['mean']:.2f}"))
        ax.axhline(2.0, color="k", ls=":", lw=1.0)
        handles += [Patch(fc="0.6", alpha=0.35, label="95% band of the mean, χ²(2 dof)"
                          + (f", n ≥ {nmin}" if nmin else "")),
                    Line2D([], [], color="k", ls=":", lw=1.0, label="calibrated: 2")]
        vals = np.asarray(vals, float)
        vals = vals[np.isfinite(vals) & (vals > 0)]
        log = vals.size and vals.max() / vals.min() > 10
        if log:
            ax.set_yscale("log")
        else:
            ax.set_ylim(0.0, vals.max() * 1.45)
        ax.set_xlabel("time t = k·dt [s]")
        ax.set_ylabel("mean of rᵀP⁻¹r over episodes [-]" + (" (log)" if log else ""))
        ax.set_title("Normalized squared residual per step (> 2: over-confident)")
        _legend_below(ax, handles, ncol=1)
        ax.tick_params(labelbottom=True)

        # tail calibration: how often the truth falls outside the predicted q-ellipse
        ax = axes[1]
        nominal = np.logspace(-3, np.log10(0.5), 25)
        thr = chi2.ppf(1.0 - nominal, 2)
        for md in drawn:
            d2 = cals[md.name]["d2"]
            k = (d2[None, :] > thr[:, None]).sum(axis=1)
            frac = k / d2.size
            lo, hi = clopper_pearson(k, d2.size, 0.95, "two")
            ax.fill_between(nominal, np.maximum(lo, 1e-5), np.maximum(hi, 1e-5), color=md.color, alpha=0.15, lw=0)
            ax.plot(nominal, np.where(k > 0, frac, np.nan), color=md.color, lw=1.8, marker="o", ms=2.5,
                    label=f"{md.label} (n = {d2.size}): {np.mean(d2 > chi2.ppf(p, 2)):.4f} outside "
                          f"the {p:g} ellipse")
        ax.plot(nominal, nominal, color="k", ls="--", lw=1.2, label="calibrated (diagonal)")
        ax.axvline(1.0 - p, color=TARGET_COLOR, ls=":", lw=1.4, label=f"1 − p = {1.0 - p:.3g}")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlim(nominal[0], nominal[-1])
        ax.set_ylim(5e-4, 1.0)
        ax.set_xlabel("predicted probability outside the ellipse, 1 − q [-] (log)")
        ax.set_ylabel("observed fraction outside [-] (log)")
        ax.set_title("Tail: true position outside the predicted q-ellipse (shade: 95%)")
        _legend_below(ax, ncol=1)
        if not drawn:
            for a in axes:
                a.text(0.5, 0.5, "no method predicts a position covariance", ha="center", va="center",
                       transform=a.transAxes)
        fig.suptitle("Calibration: the plan's predicted position N(mean, P) one step ahead vs the true position")
        return save_png(fig, path, DPI)


def plot_worst(data, worst, dt, path):
    """The largest state margin over time of the worst episodes, over the 5-95% band of all."""
    plt = pyplot()
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch
    with plt.rc_context(RC):
        fig, axes = _grid(plt, len(data), panel_h=4.4, sharey=False)
        for md, ax in zip(data, axes):
            mg = md.margins
            per = (np.nanmax(np.where(np.isfinite(mg), mg, -np.inf), axis=2) if mg.shape[2]
                   else np.full(mg.shape[:2], np.nan))
            per = np.where(np.isfinite(per), per, np.nan)[md.ok]
            K = per.shape[1]
            t = step_times(K, dt)
            handles = []
            cnt = np.sum(np.isfinite(per), axis=0)
            has = cnt > 0
            if np.any(has):
                q = np.full((3, K), np.nan)
                q[:, has] = np.nanpercentile(per[:, has], [5, 50, 95], axis=0)
                ax.fill_between(t[has], q[0, has], q[2, has], color="0.6", alpha=0.35, lw=0)
                ax.plot(t[has], q[1, has], color="0.35", lw=1.2)
                handles += [Patch(fc="0.6", alpha=0.35, label="5–95% of all episodes"),
                            Line2D([], [], color="0.35", lw=1.2, label="median episode")]
            styles = ("-", "--", "-.")
            for j, (e, value, _, _) in enumerate(worst[md.name]):
                y = np.nanmax(np.where(np.isfinite(mg[e]), mg[e], -np.inf), axis=1)
                y = np.where(np.isfinite(y), y, np.nan)
                ax.plot(t, y, color=VIOLATION_COLOR if value > 0 else md.color, lw=1.6, ls=styles[j % 3])
                handles.append(Line2D([], [], color=VIOLATION_COLOR if value > 0 else md.color, lw=1.6,
                                      ls=styles[j % 3], label=f"episode {int(md.a['index'][e])}: max {value:+.2f} m"))
            ax.axhline(0.0, color="k", lw=1.0)
            handles.append(Line2D([], [], color="k", lw=1.0, label="constraint boundary g = 0"))
            vals = [w[1] for w in worst[md.name]]
            if vals:   # zoom on the boundary: the far-away part of the episodes says nothing
                top = max(0.3, 1.3 * max(vals))
                bottom = min(-2.0, 1.6 * min(vals), -1.5 * top)
                ax.set_ylim(bottom, top)
            ax.tick_params(labelbottom=True)
            _empty_note(ax, md)
            ax.set_title(f"{md.label}: the {len(worst[md.name])} episodes with the largest margin")
            ax.set_xlabel("time t = k·dt [s]")
            ax.set_ylabel("largest state margin g [m] (> 0 violated)")
            _legend_below(ax, handles)
        fig.suptitle("State-constraint margin of the worst episodes (true state, max over constraints; "
                     "y zoomed on g = 0)")
        return save_png(fig, path, DPI)

