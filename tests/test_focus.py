"""Pictures of one moment of a recording: the time cursor at a step, the scene framed on the vehicle
and a constraint, and no viewer notice over the data."""
import time

import numpy as np
import pytest

from cilqg import geometry
from montecarlo.recording import scene as scene_mod
from montecarlo.recording.viewer import ScreenshotUnavailable, screenshot, vulkan_icd_files
from synthetic import episode, scenario, written  # noqa: F401  (module-scoped fixtures)
from test_recorders import count_near, png_pixels, rrd_rows

STEP = 4   # the synthetic episode collides at its last step only (N_STEPS - 1 = 9)


def inside(points, bounds):
    (x0, x1), (y0, y1) = bounds
    p = np.asarray(points, dtype=float).reshape(-1, 2)
    return bool(np.all((p[:, 0] >= x0) & (p[:, 0] <= x1) & (p[:, 1] >= y0) & (p[:, 1] <= y1)))


def area(bounds):
    (x0, x1), (y0, y1) = bounds
    return (x1 - x0) * (y1 - y0)


def test_focus_bounds_frame_the_vehicle_and_the_constraint(written, scenario, episode):
    from montecarlo.recording.focus import _strips_at, focus_bounds

    rrd = written[1]["rrd"]
    s = episode.steps[STEP]
    ego = geometry.oriented_box(s.true_state[0], s.true_state[1], s.true_state[3], scenario.vehicle_length,
                                scenario.vehicle_width)
    whole = scene_mod.scene_bounds(scenario, scene_mod.episode_view_points(episode))
    for i, ob in enumerate(scenario.obstacles):
        b = focus_bounds(rrd, STEP, f"obstacle{i}")
        assert inside(ego, b) and inside(geometry.grown_polygon(ob.vertices, ob.margin), b)
        assert area(b) < 0.5 * area(whole), "framed on the moment, not the road"
    other = scenario.obstacles[1]
    b = focus_bounds(rrd, STEP, "obstacle0")
    assert not inside(geometry.grown_polygon(other.vertices, other.margin), b)
    # a moving obstacle's constraint: its footprint and its margin about its true centre (the prediction
    # ran far ahead and squeezed the moment into a corner of the picture)
    moving = focus_bounds(rrd, STEP, "moving0")
    ob = scenario.moving_obstacles[0]
    c = np.asarray(s.obstacle_true[0], float)[:2]
    angles = np.linspace(0, 2 * np.pi, 16)
    circle = c + ob.margin * np.stack([np.cos(angles), np.sin(angles)], 1)
    assert inside(ego, moving) and inside(circle, moving)
    # the recording draws that margin: a circle of radius `margin` about the true centre, at every step
    (drawn,) = _strips_at(rrd, {"/world/moving/0/margin"}, STEP)["/world/moving/0/margin"]
    assert np.allclose(np.linalg.norm(np.asarray(drawn) - c, axis=1), ob.margin, atol=1e-4)
    alone = focus_bounds(rrd, STEP, "speed")
    assert inside(ego, alone) and area(alone) < area(b)
    with pytest.raises(LookupError):
        focus_bounds(rrd, -1, "obstacle0")


def test_focused_copy_holds_the_recording_and_a_focused_blueprint(written, tmp_path):
    from rerun.chunk import RrdReader

    from montecarlo.recording.focus import focus_bounds, focused_copy

    src = written[1]["rrd"]
    dst = focused_copy(src, tmp_path / "focused.rrd", STEP, "obstacle0")
    assert rrd_rows(dst) == rrd_rows(src)
    reader = RrdReader(dst)
    assert [(r.application_id, r.recording_id) for r in reader.recordings()] == \
        [(r.application_id, r.recording_id) for r in RrdReader(src).recordings()]
    values = blueprint_values(dst)
    assert values["TimePanelBlueprint:time_selection"] == {"min": STEP, "max": STEP}
    assert values["TimePanelBlueprint:timeline"] == "step"
    (x0, x1), (y0, y1) = focus_bounds(src, STEP, "obstacle0")
    assert values["VisualBounds2D:range"] == {"x_range": [x0, x1], "y_range": [-y1, -y0]}   # world is y-mirrored
    # the margins plot: its y range shows the largest margin (0.4, moving0 at step 9) under some headroom
    low, high = values["ScalarAxis:range"]
    assert low < 0.0 < 0.4 < high and (high - 0.4) >= 0.1 * (high - low)
    assert values["ContainerBlueprint:row_shares"] == [1.0, 1.0, 2.0, 1.0]   # twice as tall: its legend fits


def blueprint_values(rrd):
    """``{column: last value}`` of the default blueprint of a recording."""
    from rerun.chunk import RrdReader

    reader = RrdReader(rrd)
    values = {}
    for chunk in reader.stream(store=reader.blueprints()[0]):
        rb = chunk.to_record_batch()
        for name in rb.schema.names:
            if name.startswith(("TimePanelBlueprint:", "VisualBounds2D:", "ScalarAxis:")):
                values[name] = rb.column(name).to_pylist()[-1][0]
            elif name == "ContainerBlueprint:row_shares":
                values[name] = rb.column(name).to_pylist()[-1]
    return values


def test_the_episode_blueprint_gives_the_margins_plot_room_for_its_legend(written):
    """Six margins in a plot a quarter of the column tall: the legend was cut off (obstacle1 missing)."""
    values = blueprint_values(written[1]["rrd"])
    assert values["ContainerBlueprint:row_shares"] == [1.0, 1.0, 2.0, 1.0]
    assert "ScalarAxis:range" not in values   # the whole episode: the viewer fits the margins itself


def test_first_violation_is_the_earliest_state_margin_above_zero(scenario, tmp_path):
    from montecarlo.recording.focus import first_violation, margin_series
    from montecarlo.recording.recorders import record_episode
    from synthetic import SEED, make_episode

    ep = make_episode(scenario)   # moving0's margin is -5 + 0.6 k: above 0 at step 9 only
    ep.steps[2].control_margins = np.array([0.5, -2.0, -0.2, -0.3])   # a control bound: not a violation
    ep.steps[6].state_margins = np.array([-2.4, 0.033, -1.4])          # obstacle1, by 3.3 cm
    rrd = record_episode(tmp_path, scenario, ep, formats=("rrd",), seed_info=SEED)["rrd"]
    series = margin_series(rrd)
    assert sorted(series) == ["accel_max", "accel_min", "curvature_max", "curvature_min", "moving0", "obstacle0",
                              "obstacle1"]
    steps, values = series["moving0"]
    assert steps.tolist() == list(range(10)) and values == pytest.approx([-5.0 + 0.6 * k for k in range(10)])
    v = first_violation(rrd)
    assert (v.step, v.constraint) == (6, "obstacle1") and v.margin == pytest.approx(0.033)
    ep.steps[6].state_margins = np.array([-2.4, -2.0, -1.4])
    later = record_episode(tmp_path / "b", scenario, ep, formats=("rrd",), seed_info=SEED)["rrd"]
    assert first_violation(later)[:2] == (9, "moving0")
    ep.steps[9].state_margins = np.array([-2.1, -2.0, -0.1])
    none = record_episode(tmp_path / "c", scenario, ep, formats=("rrd",), seed_info=SEED)["rrd"]
    assert first_violation(none) is None


@pytest.mark.parametrize("values", [[-21.8, -5.0, 0.033, -3.0], [-0.2, 0.5, -1.0], [-5.0, -1.2, -3.0], [-0.05, 0.01],
                                    [0.0, 0.0], [2.0]])
def test_margin_range_shows_the_largest_margin_and_zero(values):
    """The margins plot of a picture: 0 and the largest margin inside, with headroom above it; a
    violation of a centimetre a visible part of the height (not 0.05 % of a 21 m span)."""
    from montecarlo.recording.focus import margin_range

    series = {"a": (np.arange(len(values)), np.array(values)), "b": (np.arange(2), np.array([-9.0, np.nan]))}
    low, high = margin_range(series)
    top = max(max(values), 0.0)
    assert low < min(0.0, max(values)) and top < high
    assert high - top >= 0.1 * (high - low)
    if max(values) > 0:
        assert max(values) >= 0.05 * (high - low)
    assert margin_range({}) is None


def notice_pixels(img):
    """Pixels of the viewer's orange notification icon in the top right corner (the software-rasterizer toast)."""
    h, w = img.shape[:2]
    return count_near(img[: int(0.16 * h), int(0.6 * w):], (255, 122, 12), tol=30)


@pytest.mark.viewer
def test_focused_screenshot_shows_the_moment(written, tmp_path):
    rrd = written[1]["rrd"]
    if not vulkan_icd_files():
        t0 = time.monotonic()
        with pytest.raises(ScreenshotUnavailable):
            screenshot(rrd, tmp_path / "x.png", timeout=60, step=STEP, constraint="obstacle0")
        assert time.monotonic() - t0 < 20.0
        return
    whole = png_pixels(screenshot(rrd, tmp_path / "whole.png", timeout=60))
    focused = png_pixels(screenshot(rrd, tmp_path / "focused.png", timeout=60, step=STEP, constraint="obstacle0"))
    assert focused.shape == whole.shape
    # the recording as saved shows its last step (a collision, magenta); the focused picture does not
    assert count_near(whole, scene_mod.COLLISION_RGB) > 200
    assert count_near(focused, scene_mod.COLLISION_RGB) == 0, "time cursor not at the step"
    assert count_near(focused, scene_mod.EGO_TRUE_RGB) > 200, "ego not drawn"
    # zoomed in on the vehicle and obstacle0: both drawn much larger than in the whole-road view
    assert count_near(focused, scene_mod.OBSTACLE_RGB) > 2 * count_near(whole, scene_mod.OBSTACLE_RGB)
    assert count_near(focused, scene_mod.MARGIN_RGB) > 2 * count_near(whole, scene_mod.MARGIN_RGB)
    assert not list(tmp_path.glob("*.part.png"))
    # explicit bounds frame what they say: far from the obstacles only the ego shows
    s_focus = png_pixels(screenshot(rrd, tmp_path / "b.png", timeout=60, step=STEP, bounds=(-5.0, 30.0, -40.0, -25.0)))
    assert count_near(s_focus, scene_mod.OBSTACLE_RGB) == 0
    with pytest.raises(ScreenshotUnavailable, match="bounds"):
        screenshot(rrd, tmp_path / "c.png", step=STEP, bounds=(1.0, 0.0, 0.0, 1.0))
    with pytest.raises(ScreenshotUnavailable, match="step -1"):
        screenshot(rrd, tmp_path / "d.png", step=-1)


@pytest.mark.viewer
def test_screenshots_carry_no_viewer_notice(written, tmp_path):
    """On a software rasterizer the viewer pops up a notice over the top-right plot; not in our pictures."""
    if not vulkan_icd_files():
        pytest.skip("needs a Vulkan driver (headless screenshots)")
    img = png_pixels(screenshot(written[1]["rrd"], tmp_path / "a.png", timeout=60))
    assert notice_pixels(img) == 0


@pytest.mark.viewer
def test_replay_screenshot_shows_the_first_violation(scenario, tmp_path, capsys):
    """``replay --screenshot`` pictured the whole episode with the time cursor on its last step; it
    now holds the cursor on the first violated step and frames the scene on it."""
    from montecarlo import cli
    from montecarlo.recording.recorders import record_episode
    from synthetic import SEED, make_episode

    if not vulkan_icd_files():
        pytest.skip("needs a Vulkan driver (headless screenshots)")
    ep = make_episode(scenario)                                   # a collision at its last step, 9
    ep.steps[6].state_margins = np.array([-2.4, 0.033, -1.4])     # obstacle1 violated by 3.3 cm at step 6
    record_episode(tmp_path / "rec", scenario, ep, seed_info=SEED)
    png = tmp_path / "shot.png"
    assert cli.main(["replay", str(tmp_path / "rec"), "--screenshot", str(png)]) == 0
    out = capsys.readouterr().out
    assert out == f"cilqg episode 3 at step 6 (obstacle1 violated by 0.033 m): {png}\n"
    img = png_pixels(png)
    assert count_near(img, scene_mod.COLLISION_RGB) == 0, "time cursor on the last step"
    assert count_near(img, scene_mod.EGO_TRUE_RGB) > 200, "ego not drawn"
