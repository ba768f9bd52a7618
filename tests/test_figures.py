"""Tests of montecarlo.reporting.figures (``cilqg figures``), its helpers and plot_plan (``cilqg plan --plot``)."""
import json
import struct

import numpy as np
import pytest

from cilqg import geometry
from cilqg.problem import METHODS, closed_loop_covariance, plan_margins, solve
from montecarlo import cli
from montecarlo.reporting import figures, style
from montecarlo.reporting.planning import plan_figure, plot_plan
from obstacle_views import check_obstacles_in_view
from scenarios.loader import builtin_names, load

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
FIGURE_FILES = [f for f, _, _ in figures.FIGURES]
RESULT_KEYS = {"status", "solve_ms", "chance_margin", "control_margin", "min_speed", "final_speed", "cost",
               "outer_iterations", "inner_iterations", "final_position"}


def png_size(path):
    """``(width, height)`` from a PNG's IHDR chunk."""
    data = path.read_bytes()
    assert data[:8] == PNG_MAGIC, f"{path.name} is not a PNG"
    return struct.unpack(">II", data[16:24])


def leftovers(folder):
    return [p.name for p in folder.iterdir() if p.name.startswith(".") or p.name.endswith(".tmp")]


# --------------------------------------------------------------------------- helpers
def test_ellipse_radius_is_chi2_two_dof():
    for p in (0.5, 0.9, 0.98):
        assert geometry.confidence_radius2(p) == pytest.approx(-2.0 * np.log(1.0 - p), rel=1e-12)


def test_grown_polygon_is_the_minkowski_sum_with_a_disc():
    square = np.array([[0.0, 0.0], [2.0, 0.0], [2.0, 1.0], [0.0, 1.0]])
    r = 0.5
    g = geometry.grown_polygon(square, r)
    x, y = g[:, 0], g[:, 1]
    area = 0.5 * abs(np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y))
    assert area == pytest.approx(2.0 + 2 * (2.0 + 1.0) * r + np.pi * r ** 2, rel=2e-3)
    assert g.min(axis=0) == pytest.approx([-r, -r]) and g.max(axis=0) == pytest.approx([2 + r, 1 + r])
    assert np.array_equal(geometry.grown_polygon(square, 0.0), square)


def test_constraint_function_matches_plan_margins():
    sc = load("two-static")
    problem = sc.problem()
    for method in ("cilqg", "cilqr"):
        plan = solve(problem, method)
        cov = closed_loop_covariance(problem, plan.states, plan.controls)
        cf = figures.constraint_function(problem, plan.states, cov)
        assert cf.shape == (problem.horizon,)
        assert cf.max() == pytest.approx(plan_margins(problem, plan)[0], abs=1e-12)


# --------------------------------------------------------------------------- plot_plan
def test_plot_plan_writes_a_png(tmp_path):
    sc = load("dynamic")  # static-free, with a moving obstacle
    problem = sc.problem()
    plans = {m: solve(problem, m) for m in ("cilqg", "open-cilqg")}
    out = tmp_path / "plan.png"
    assert plot_plan(sc, problem, plans, out) == out
    w, h = png_size(out)
    assert out.stat().st_size > 10_000 and w >= 1000 and h >= 300
    assert leftovers(tmp_path) == []


def test_the_plan_plot_says_when_a_plan_stops_before_an_obstacle(solved_builtins):
    """Open CILQG's two-static plan stops before the gap: its legend entry said only '(converged)'."""
    s = solved_builtins["two-static"]
    plt = style.pyplot()
    fig = plan_figure(s.scenario, s.problem, {m: s.plans[m] for m in ("cilqg", "open-cilqg")})
    try:
        labels = [t.get_text() for ax in fig.axes if ax.get_legend() for t in ax.get_legend().get_texts()]
        labels += [t.get_text() for leg in fig.legends for t in leg.get_texts()]
    finally:
        plt.close(fig)
    blocked = s.plans["open-cilqg"].blocked_by
    assert blocked and any(f"(converged; stops before {blocked})" in t for t in labels), labels
    assert any(t.endswith("(converged)") for t in labels)   # CILQG passes


def test_plot_plan_static_scenario_and_own_covariance(tmp_path):
    sc = load(builtin_names()[0])
    problem = sc.problem()
    out = tmp_path / "sub" / "plan.png"  # a missing folder is created
    plot_plan(sc, problem, {"cilqg": solve(problem, "cilqg")}, out, covariance="own")
    assert out.stat().st_size > 10_000
    with pytest.raises(ValueError):
        plot_plan(sc, problem, {}, tmp_path / "x.png", covariance="bogus")


def test_a_failed_save_leaves_nothing(tmp_path, monkeypatch):
    import matplotlib.figure

    def broken_savefig(self, fh, **kw):
        fh.write(PNG_MAGIC + b"half")
        raise RuntimeError("disk full")

    sc = load("two-static")
    problem = sc.problem()
    monkeypatch.setattr(matplotlib.figure.Figure, "savefig", broken_savefig)
    with pytest.raises(RuntimeError):
        plot_plan(sc, problem, {"cilqr": solve(problem, "cilqr")}, tmp_path / "plan.png")
    assert list(tmp_path.iterdir()) == []


# --------------------------------------------------------------------------- cilqg figures
@pytest.fixture(scope="module")
def figures_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("figures")
    rc = cli.main(["figures", "--out", str(out)])
    return rc, out


def test_figures_writes_the_four_pngs(figures_run):
    rc, out = figures_run
    assert rc == 0
    for name in FIGURE_FILES:
        path = out / name
        assert path.exists(), name
        assert path.stat().st_size > 10_000, name
        w, h = png_size(path)
        assert w >= 1200 and h >= 600, (name, w, h)
    assert leftovers(out) == []


def test_figures_json(figures_run):
    _, out = figures_run
    doc = json.loads((out / "figures.json").read_text())
    assert set(doc) == {"p", "figures", "results"}
    assert sorted(doc["figures"]) == sorted(FIGURE_FILES)
    assert set(doc["results"]) == set(builtin_names())
    for sc_name, per in doc["results"].items():
        assert doc["p"][sc_name] == load(sc_name).p
        assert set(per) == set(METHODS)
        for method, r in per.items():
            assert set(r) == RESULT_KEYS, (sc_name, method)
            assert isinstance(r["status"], str)
            assert r["solve_ms"] > 0 and r["min_speed"] >= 0
            assert np.isfinite([r["chance_margin"], r["control_margin"]]).all()


def test_figures_json_margins_agree_with_plan_margins(figures_run):
    _, out = figures_run
    r = json.loads((out / "figures.json").read_text())["results"]["two-static"]
    problem = load("two-static").problem()
    chance, control = plan_margins(problem, solve(problem, "cilqg"))
    assert r["cilqg"]["chance_margin"] == pytest.approx(chance, abs=1e-9)
    assert r["cilqg"]["control_margin"] == pytest.approx(control, abs=1e-9)


def test_figures_for_a_subset_of_scenarios(tmp_path, capsys):
    out = tmp_path / "new" / "dir"
    assert cli.main(["figures", "--out", str(out), "--scenarios", "curved-static"]) == 0
    assert sorted(p.name for p in out.iterdir()) == ["fig4_curved_static.png", "figures.json"]
    doc = json.loads((out / "figures.json").read_text())
    assert list(doc["results"]) == ["curved-static"]
    printed = capsys.readouterr().out
    assert "curved-static" in printed and "open-cilqg" in printed


@pytest.mark.parametrize("argv, needle", [
    (["--scenarios", "two-static,no-such-scenario"], "no-such-scenario"),
    (["--scenarios", " , "], "no scenario"),
])
def test_bad_scenarios_exit_2(tmp_path, capsys, argv, needle):
    out = tmp_path / "out"
    assert cli.main(["figures", "--out", str(out)] + argv) == 2
    err = capsys.readouterr().err
    assert needle in err and len(err.strip().splitlines()) == 1
    assert not out.exists()


def test_out_is_a_file_exits_2(tmp_path, capsys):
    f = tmp_path / "file"
    f.write_text("x")
    assert cli.main(["figures", "--out", str(f), "--scenarios", "dynamic"]) == 2
    assert "not a folder" in capsys.readouterr().err


# --------------------------------------------------------------------------- obstacles inside the panels
@pytest.fixture(scope="module")
def solved_builtins():
    return {name: figures.solve_scenario(load(name)) for name in builtin_names()}


def test_every_static_obstacle_is_inside_the_panels_of_the_figures(solved_builtins):
    plt = style.pyplot()
    checked = {}
    for name, sc_name, _ in figures.FIGURES:
        fig = figures.build_figure(name, solved_builtins[sc_name])
        try:
            n = len(solved_builtins[sc_name].problem.polygons)
            checked[name] = len(check_obstacles_in_view(fig, n))
        finally:
            plt.close(fig)
    # not vacuous: the figures of the scenarios with static obstacles have such panels
    assert checked == {"fig2_two_static.png": 2, "fig3_open_closed.png": 1, "fig4_curved_static.png": 2,
                       "fig5_dynamic.png": 0}


def test_every_static_obstacle_is_inside_the_plan_plot(solved_builtins):
    plt = style.pyplot()
    for sc_name, s in solved_builtins.items():
        fig = plan_figure(s.scenario, s.problem, {"cilqg": s.plans["cilqg"]})
        try:
            panels = check_obstacles_in_view(fig, len(s.problem.polygons))
            assert len(panels) == (1 if len(s.problem.polygons) else 0), sc_name
        finally:
            plt.close(fig)


def test_every_moving_margin_circle_is_inside_the_plan_plot(solved_builtins):
    """dynamic's obstacle margins (4.7 m circles, dotted) were clipped at the top of the axes."""
    from matplotlib.patches import Circle
    plt = style.pyplot()
    s = solved_builtins["dynamic"]
    fig = plan_figure(s.scenario, s.problem, {"cilqg-cl": solve(s.problem, "cilqg-cl")})
    try:
        ax = fig.axes[0]
        circles = [p for p in ax.patches if isinstance(p, Circle)]
        assert len(circles) == 6   # steps 0, 10, ..., 50
        (x0, x1), (y0, y1) = ax.get_xlim(), ax.get_ylim()
        for c in circles:
            (cx, cy), r = c.center, c.radius
            assert x0 <= cx - r and cx + r <= x1 and y0 <= cy - r and cy + r <= y1, (c.center, r, (x0, x1, y0, y1))
    finally:
        plt.close(fig)


def test_every_constraint_curve_reaches_its_panel(solved_builtins):
    """Each curve of a constraint-function panel shows at least four steps, its maximum (printed in
    its legend entry) among them: Fig. 3's Open CILQG under the closed-loop belief (max -5.18) showed
    only a sliver at k = 50 above the panel's bottom, its legend entry had no line to point at."""
    plt = style.pyplot()
    seen = 0
    for name, sc_name, _ in figures.FIGURES:
        fig = figures.build_figure(name, solved_builtins[sc_name])
        try:
            for ax in fig.axes:
                if "constraint function" not in ax.get_title():
                    continue
                y0, y1 = ax.get_ylim()
                for line in ax.get_lines():
                    y = np.asarray(line.get_ydata(), float)
                    if y.size > 2 and np.isfinite(y).any():   # the curves, not the zero line
                        shown = int(np.sum((y > y0) & (y < y1)))
                        assert shown >= 4, (name, line.get_color(), np.nanmax(y), (y0, y1))
                        seen += 1
        finally:
            plt.close(fig)
    assert seen >= 9   # fig 2: 3 curves, fig 3: 3, figs 4 and 5: at least 3 between them


def test_two_moving_obstacles_step_labels_do_not_overlap():
    """A second obstacle on the first one's path, slower, reaches at step 50 where the first is at
    step 40: their step labels sit on opposite sides of the marks, apart."""
    from scenarios.loader import BUILTIN_DIR, loads
    second = ("\n[[moving_obstacles]]\npath = [[0.0, 0.0], [20.0, -1.0], [300.0, -1.0]]\nspeed = 3.2\nstart = 0.0\n"
              "cov0_std = [0.2, 0.2]\ncov_rate_std = [0.3, 0.3]\nmargin = 4.7\nlength = 4.5\nwidth = 1.8\n")
    sc = loads((BUILTIN_DIR / "dynamic.toml").read_text() + second, "<two-moving>")
    problem = sc.problem()
    np.testing.assert_allclose(problem.mov_mean[1][50], problem.mov_mean[0][40], atol=1e-9)
    plt = style.pyplot()
    fig = plan_figure(sc, problem, {"cilqg": solve(problem, "cilqg")})
    try:
        fig.canvas.draw()
        ax = fig.axes[0]
        boxes = [(t.get_text(), t.get_window_extent()) for t in ax.texts]
        assert sorted(text for text, _ in boxes) == sorted([str(k) for k in range(0, 51, 10)] * 2)
        for i, (a, box_a) in enumerate(boxes):
            for b, box_b in boxes[i + 1:]:
                assert not box_a.overlaps(box_b), (a, b)
    finally:
        plt.close(fig)


def test_fig5_step_labels_lie_on_no_footprint(solved_builtins):
    """Fig. 5 (b): a method whose footprint is away from CILQG's group is labelled with its step, and
    no step label lies across a footprint (each label's box is apart from every footprint's box)."""
    from matplotlib.patches import Polygon
    plt = style.pyplot()
    fig = figures.build_figure("fig5_dynamic.png", solved_builtins["dynamic"])
    try:
        fig.canvas.draw()
        ax = next(a for a in fig.axes if a.get_title().startswith("(b)"))
        labels = [t for t in ax.texts if t.get_text().startswith("k = ")]
        footprints = [p for p in ax.patches if isinstance(p, Polygon) and not p.get_fill()]
        snaps = 3
        assert len(footprints) == snaps * 4   # the paper's four methods
        # the moving obstacle's, CILQG's, and Open CILQG's (far behind the group) at each snapshot
        assert len(labels) == 3 * snaps
        for text in labels:
            box = text.get_window_extent()
            for patch in footprints:
                assert not box.overlaps(patch.get_window_extent()), text.get_text()
    finally:
        plt.close(fig)
