"""Episode recorders (MCAP, Rerun) and the replay helpers, on a small synthetic episode."""
import json
import os
import pickle
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest

from cilqg import geometry

from montecarlo.recording import protobuf_wire, recorders, scene as scene_mod
from montecarlo.recording.recorders import McapRecorder, RerunRecorder, record_episode
from montecarlo.recording.catalog import episode_paths
from montecarlo.recording.viewer import ScreenshotUnavailable, screenshot, vulkan_icd_files

from synthetic import N_STEPS, SEED, box, episode, make_episode, make_scenario, scenario, written  # noqa: F401


# --------------------------------------------------------------------------- MCAP
def read_mcap(path):
    from mcap.decoder import DecoderFactory as McapDecoderFactory
    from mcap.reader import make_reader
    from mcap_protobuf.decoder import DecoderFactory

    class JsonDecoderFactory(McapDecoderFactory):
        def decoder_for(self, message_encoding, schema):
            if message_encoding == "json" and schema is not None and schema.encoding == "jsonschema":
                return lambda data: json.loads(data)
            return None

    msgs = {}
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory(), JsonDecoderFactory()])
        metadata = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
        summary = reader.get_summary()
        for schema, channel, message, decoded in reader.iter_decoded_messages(log_time_order=True):
            msgs.setdefault(channel.topic, []).append((schema, channel, message, decoded))
    return msgs, metadata, summary


def test_paths(written):
    d, paths = written
    rrd, mcap = episode_paths(d, "cilqg", 3)
    assert paths == {"mcap": mcap, "rrd": rrd}
    assert rrd.is_file() and mcap.is_file()
    assert not list((d / "episodes").glob("*.part"))


def test_mcap_reads_back(written, episode):
    msgs, metadata, summary = read_mcap(written[1]["mcap"])
    topics = ("/scene", "/tf", "/state", "/control", "/margins", "/planner")
    assert sorted(msgs) == sorted(topics)
    for topic in topics:
        assert len(msgs[topic]) == N_STEPS, topic
    assert summary.statistics.message_count == N_STEPS * len(topics)
    for topic in ("/state", "/control", "/margins", "/planner"):
        schema, channel = msgs[topic][0][0], msgs[topic][0][1]
        assert channel.message_encoding == "json" and schema.encoding == "jsonschema"
        assert json.loads(schema.data)["type"] == "object"
    for i, s in enumerate(episode.steps):
        t_ns = round(s.t * 1e9)
        for topic in topics:
            assert msgs[topic][i][2].log_time == msgs[topic][i][2].publish_time == t_ns
        state = msgs["/state"][i][3]
        assert state == json.loads(msgs["/state"][i][2].data)
        np.testing.assert_array_equal(state["true_state"], s.true_state)
        np.testing.assert_array_equal(state["estimate"], s.estimate)
        np.testing.assert_array_equal(np.array(state["cov"]), s.cov)
        control = msgs["/control"][i][3]
        np.testing.assert_array_equal(control["applied"], s.applied)
        margins = msgs["/margins"][i][3]
        assert margins["state"] == dict(zip(("obstacle0", "obstacle1", "moving0"), s.state_margins.tolist()))
        assert margins["control"] == dict(zip(("accel_max", "accel_min", "curvature_max", "curvature_min"),
                                              s.control_margins.tolist()))
        planner = msgs["/planner"][i][3]
        assert planner["solve_ms"] == s.solve_ms and planner["status"] == s.status
        assert planner["fallback"] == s.fallback and planner["collision"] == s.collision
        assert (planner["outer_iterations"], planner["inner_iterations"]) == (s.outer_iterations, s.inner_iterations)
        tf = msgs["/tf"][i][3]
        assert (tf.parent_frame_id, tf.child_frame_id) == ("world", "ego")
        assert tf.translation.x == pytest.approx(s.true_state[0]) and tf.translation.y == pytest.approx(s.true_state[1])
        assert tf.rotation.z == pytest.approx(np.sin(s.true_state[3] / 2))
        scene = msgs["/scene"][i][3]
        ents = {e.id: e for e in scene.entities}
        assert {"static/obstacles", "static/margins", "ego/true", "ego/estimate", "plan", "moving/0"} <= set(ents)
        assert all(e.frame_id == "world" for e in scene.entities)
        assert len(ents["static/obstacles"].lines) == 2 and len(ents["static/obstacles"].triangles) == 2
        true_box = np.array([[p.x, p.y] for p in ents["ego/true"].lines[0].points])
        np.testing.assert_allclose(true_box.mean(axis=0), s.true_state[:2], atol=1e-9)
        # estimate footprint + its p-ellipse; plan line + ellipses every few knots (incl. the last)
        assert len(ents["ego/estimate"].lines) == 2
        assert len(ents["plan"].lines) == 1 + len(scene_mod._ellipse_indices(len(s.plan_states), 4))
    assert metadata["episode"]["method"] == "cilqg" and metadata["episode"]["index"] == "3"
    assert metadata["episode"]["scenario"] == "synthetic"
    assert json.loads(metadata["episode"]["seed_info"]) == SEED


def test_mcap_margin_polygon_and_ellipse(scenario):
    ob = scenario.obstacles[0]
    ring = geometry.grown_polygon(ob.vertices, ob.margin)
    from cilqg.geometry import signed_distance
    d = [signed_distance(p, ob.vertices)[0] for p in ring]
    np.testing.assert_allclose(d, ob.margin, rtol=1e-9)
    assert geometry.confidence_radius2(0.95) == pytest.approx(5.991464547, rel=1e-8)  # chi2_2 quantile


def test_mcap_deterministic(tmp_path, scenario, episode):
    a = record_episode(tmp_path / "a", scenario, episode, formats=("mcap",), seed_info=SEED)["mcap"]
    time.sleep(0.05)
    b = record_episode(tmp_path / "b", scenario, episode, formats=("mcap",), seed_info=SEED)["mcap"]
    assert a.read_bytes() == b.read_bytes()


# --------------------------------------------------------------------------- Rerun
def rrd_columns(path):
    """``{entity: [(step, sim_time, values), ...]}`` of the non-static rows, and the static entities."""
    from rerun.chunk import RrdReader

    rows, static = {}, set()
    for chunk in RrdReader(path).stream():
        ent = chunk.entity_path
        if chunk.is_static:
            static.add(ent)
            continue
        rb = chunk.to_record_batch()
        names = rb.schema.names
        comp = [n for n in names if n.endswith(":scalars")]
        if not comp:
            rows.setdefault(ent, []).extend([(s, None, None) for s in rb.column("step").to_pylist()])
            continue
        steps = rb.column("step").to_pylist()
        sim = rb.column("sim_time").to_pylist()
        vals = rb.column(comp[0]).to_pylist()
        rows.setdefault(ent, []).extend(zip(steps, sim, vals))
    return {k: sorted(v, key=lambda r: r[0]) for k, v in rows.items()}, static


def test_rrd_reads_back(written, episode):
    from rerun.chunk import RrdReader

    path = written[1]["rrd"]
    reader = RrdReader(path)
    (store,) = reader.recordings()
    assert store.application_id == "cilqg"
    assert store.recording_id == recorders.recording_id("cilqg", 3, SEED)
    assert reader.blueprints(), "a default blueprint is sent with the recording"
    rows, static = rrd_columns(path)
    assert {"/world/obstacles", "/world/obstacles/margins", "/world/reference", "/world"} <= static
    for ent in ("/metrics/speed", "/metrics/curvature", "/metrics/curvature_max", "/metrics/curvature_min",
                "/metrics/solve_ms", "/metrics/margin/obstacle0", "/metrics/margin/moving0",
                "/metrics/margin/accel_max", "/state/true", "/world/ego/true", "/world/ego/estimate",
                "/world/ego/estimate/ellipse", "/world/plan", "/world/plan/ellipses", "/world/moving/0",
                "/world/moving/0/ellipses"):
        assert len(rows[ent]) == N_STEPS, ent
        assert [r[0] for r in rows[ent]] == list(range(N_STEPS)), ent
    for s, (k, sim, val) in zip(episode.steps, rows["/state/true"]):
        np.testing.assert_array_equal(val, s.true_state)
    for s, (k, sim, val) in zip(episode.steps, rows["/metrics/solve_ms"]):
        assert val == [s.solve_ms]
    for name, i in (("obstacle0", 0), ("obstacle1", 1), ("moving0", 2)):
        assert [r[2][0] for r in rows[f"/metrics/margin/{name}"]] == [s.state_margins[i] for s in episode.steps]
    assert [r[2][0] for r in rows["/metrics/margin/curvature_max"]] == [s.control_margins[2] for s in episode.steps]
    assert [r[2][0] for r in rows["/metrics/curvature_max"]] == [0.2] * N_STEPS
    assert [r[2][0] for r in rows["/metrics/speed"]] == [s.true_state[2] for s in episode.steps]


# --------------------------------------------------------------------------- column path (`record_episode`)
def raw_mcap(path):
    """``[(topic, log_time, publish_time, sequence, data)]`` in log-time order."""
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        return [(ch.topic, m.log_time, m.publish_time, m.sequence, m.data)
                for _, ch, m in make_reader(f).iter_messages(log_time_order=True)]


def rrd_rows(path):
    """``{(entity, column, step): value}`` of the temporal rows (``sim_time`` in integer ns)."""
    import pyarrow as pa
    from rerun.chunk import RrdReader

    out = {}
    for chunk in RrdReader(path).stream():
        if chunk.is_static:
            continue
        rb = chunk.to_record_batch()
        steps = rb.column("step").to_pylist()
        for name in rb.schema.names:
            if name == "step" or name.startswith("rerun.") or (":" not in name and name != "sim_time"):
                continue
            col = rb.column(name)
            vals = col.cast(pa.int64()).to_pylist() if name == "sim_time" else col.to_pylist()
            for k, v in zip(steps, vals):
                if v is not None:
                    out[(chunk.entity_path, name, k)] = v
    return out


def stream_recorders(tmp_path, scenario, episode):
    """Both formats written step by step (the streaming path)."""
    out = {}
    for fmt, cls in (("mcap", McapRecorder), ("rrd", RerunRecorder)):
        kw = {"view_points": recorders.episode_view_points(episode)} if fmt == "rrd" else {}
        with cls(tmp_path / f"stream.{fmt}", scenario, episode.method, episode.index, SEED,
                 state_names=list(episode.state_names), **kw) as rec:
            for s in episode.steps:
                rec.step(s)
        out[fmt] = rec.path
    return out


def test_scene_messages_are_canonical_protobuf(written, tmp_path, scenario, episode):
    """The hand-encoded /scene messages are what ``SerializeToString(deterministic=True)`` gives."""
    from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate

    for path in (written[1]["mcap"], stream_recorders(tmp_path, scenario, episode)["mcap"]):
        scenes = [m[4] for m in raw_mcap(path) if m[0] == "/scene"]
        assert len(scenes) == N_STEPS
        for data in scenes:
            assert SceneUpdate.FromString(data).SerializeToString(deterministic=True) == data
    # points with zero coordinates (proto3 leaves them out) and -0.0 (kept)
    xyz = np.array([[0.0, 1.0, 0.0], [-0.0, 0.0, 2.5], [1.0, 2.0, 3.0], [0.0, 0.0, 0.0]])
    data, off = protobuf_wire.encode_points(xyz, np.full(len(xyz), protobuf_wire.foxglove_fields().line_points_key, np.uint8))
    from foxglove_schemas_protobuf.LinePrimitive_pb2 import LinePrimitive
    from foxglove_schemas_protobuf.Point3_pb2 import Point3
    ref = LinePrimitive(points=[Point3(x=p[0], y=p[1], z=p[2]) for p in xyz]).SerializeToString(deterministic=True)
    assert data == ref and off[-1] == len(ref)


def test_episode_path_matches_streaming_path(written, tmp_path, scenario, episode):
    """`record_episode` (column-wise) writes what the per-step recorders write."""
    streamed = stream_recorders(tmp_path, scenario, episode)
    assert raw_mcap(written[1]["mcap"]) == raw_mcap(streamed["mcap"])
    cols, rows = rrd_rows(written[1]["rrd"]), rrd_rows(streamed["rrd"])
    assert len(rows) > 20 * N_STEPS
    for key, v in rows.items():
        assert cols.get(key) == v, key
    # the only extra: the collision label is cleared again on the rows without a collision
    extra = {k: v for k, v in cols.items() if k not in rows}
    assert extra and all(k[:2] == ("/world/ego/true", "LineStrips2D:labels") and v == [] for k, v in extra.items())


def test_rrd_episode_rows_match_records(written, scenario, episode):
    """One row per step and entity, holding the step's values."""
    rows = rrd_rows(written[1]["rrd"])
    ents = {k[0] for k in rows}
    per_step = ("/world/ego/true", "/world/ego/trail", "/world/ego/estimate", "/world/ego/estimate/ellipse",
                "/world/plan", "/world/plan/ellipses", "/world/moving/0", "/world/moving/0/prediction",
                "/world/moving/0/ellipses", "/metrics/speed", "/metrics/nees", "/state/cov", "/planner/status")
    assert set(per_step) <= ents
    for ent in ents:
        assert sorted(k[2] for k in rows if k[0] == ent and k[1] == "sim_time") == list(range(N_STEPS)), ent
    n_ell = len(scene_mod._ellipse_indices(scenario.horizon + 1, 4))
    for s in episode.steps:
        k = s.k
        for ent in ents:
            assert rows[(ent, "sim_time", k)] == round(s.t * 1e9), (ent, k)
        (box,) = rows[("/world/ego/true", "LineStrips2D:strips", k)]
        want = scene_mod.closed(geometry.oriented_box(s.true_state[0], s.true_state[1], s.true_state[3],
                                                      scenario.vehicle_length, scenario.vehicle_width))
        np.testing.assert_allclose(box, want, rtol=1e-6, atol=1e-5)
        rgb = scene_mod.COLLISION_RGB if s.collision else scene_mod.EGO_TRUE_RGB
        assert rows[("/world/ego/true", "LineStrips2D:colors", k)] == [int.from_bytes(bytes(rgb) + b"\xff", "big")]
        (plan,) = rows[("/world/plan", "LineStrips2D:strips", k)]
        np.testing.assert_array_equal(plan, s.plan_states[:, :2].astype(np.float32))
        ellipses = rows[("/world/plan/ellipses", "LineStrips2D:strips", k)]
        assert len(ellipses) == n_ell and all(len(e) == 25 for e in ellipses)
        (trail,) = rows[("/world/ego/trail", "LineStrips2D:strips", k)]
        np.testing.assert_array_equal(trail, [x.true_state[:2].astype(np.float32) for x in episode.steps[:k + 1]])
        assert rows[("/metrics/nees", "Scalars:scalars", k)] == [s.nees]
        np.testing.assert_array_equal(rows[("/state/cov", "Scalars:scalars", k)], s.cov.ravel())
        (text,) = rows[("/planner/status", "TextLog:text", k)]
        assert text == (f"{s.status} outer={s.outer_iterations} inner={s.inner_iterations} "
                        f"fallback={s.fallback}")


def test_record_episode_reuses_geometry_only_for_the_same_records(tmp_path, scenario):
    """The frames kept for the second format are not used once a record changed."""
    ep = make_episode(scenario, steps=4)
    record_episode(tmp_path / "a", scenario, ep, formats=("mcap",))
    ep.steps[2].plan_states = ep.steps[2].plan_states + np.array([0.0, 1.0, 0.0, 0.0])
    b = record_episode(tmp_path / "b", scenario, ep, formats=("mcap",))["mcap"]
    fresh = make_episode(scenario, steps=4)
    fresh.steps[2].plan_states = ep.steps[2].plan_states
    scene_mod._SCENES.clear()
    c = record_episode(tmp_path / "c", scenario, fresh, formats=("mcap",))["mcap"]
    assert b.read_bytes() == c.read_bytes()


# --------------------------------------------------------------------------- atomicity
@pytest.mark.parametrize("cls", [McapRecorder, RerunRecorder])
def test_abort_leaves_nothing(tmp_path, scenario, episode, cls):
    path = tmp_path / ("ep." + ("mcap" if cls is McapRecorder else "rrd"))
    rec = cls(path, scenario, "cilqg", 0, SEED)
    for s in episode.steps[:3]:
        rec.step(s)
    assert rec.part_path.exists() and not path.exists()
    rec.abort()
    assert not path.exists() and not rec.part_path.exists()

    with pytest.raises(ZeroDivisionError):
        with cls(path, scenario, "cilqg", 1, SEED) as rec:
            for i, s in enumerate(episode.steps):
                rec.step(s)
                if i == 4:
                    1 / 0
    assert not path.exists() and not rec.part_path.exists()
    assert os.listdir(tmp_path) == []


@pytest.mark.filterwarnings("ignore:RRD file has no footer")
def test_killed_recorder_leaves_no_final_file(tmp_path, scenario, episode):
    data = tmp_path / "episode.pkl"
    data.write_bytes(pickle.dumps((scenario, episode.steps[:4])))
    script = textwrap.dedent(f"""
        import pickle, sys, time
        from montecarlo.recording.recorders import McapRecorder, RerunRecorder
        sc, steps = pickle.load(open({str(data)!r}, "rb"))
        recs = [McapRecorder({str(tmp_path / 'ep.mcap')!r}, sc, "cilqg", 0, {{}}),
                RerunRecorder({str(tmp_path / 'ep.rrd')!r}, sc, "cilqg", 0, {{}})]
        for s in steps:
            for r in recs:
                r.step(s)
        print("ready", flush=True)
        time.sleep(120)
    """)
    proc = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "ready"
    finally:
        proc.kill()  # SIGKILL, mid-episode
        proc.wait(timeout=30)
    assert not (tmp_path / "ep.mcap").exists() and not (tmp_path / "ep.rrd").exists()
    # what was flushed before the kill is still there, in the .part files
    rows, _ = rrd_columns(tmp_path / "ep.rrd.part")
    assert [r[0] for r in rows["/metrics/speed"]] == [0, 1, 2, 3]
    from mcap.stream_reader import StreamReader
    from mcap.records import Message
    n = 0
    try:
        with open(tmp_path / "ep.mcap.part", "rb") as f:
            for record in StreamReader(f, skip_magic=False).records:
                n += isinstance(record, Message)
    except Exception:
        pass  # the truncated end of the file
    assert n == 4 * 6


# --------------------------------------------------------------------------- screenshot
def png_pixels(path):
    from PIL import Image
    return np.asarray(Image.open(path).convert("RGB")).astype(int)


def count_near(img, rgb, tol=12):
    return int(np.sum(np.all(np.abs(img - np.array(rgb)) <= tol, axis=-1)))


def test_scene_share_counts_the_scenes_colours_only(tmp_path):
    from PIL import Image
    from montecarlo.recording.viewer import SCENE_MIN_SHARE, scene_share
    img = np.full((100, 200, 3), 13, np.uint8)            # the viewer's dark background
    img[:10, :] = (130, 130, 130)                          # its grey panels (and the reference's grey): not counted
    img[50:55, 10:30] = scene_mod.OBSTACLE_RGB             # 100 obstacle pixels in the scene (left 3/5)
    img[60:62, 10:30] = np.array(scene_mod.PLAN_RGB) + 10  # 40 plan pixels, within the tolerance
    img[70:80, 130:190] = scene_mod.PLAN_RGB               # a plot's line in the same colour: not the scene
    Image.fromarray(img).save(tmp_path / "s.png")
    assert scene_share(tmp_path / "s.png") == pytest.approx(140 / 20000)
    img[50:62] = 13
    Image.fromarray(img).save(tmp_path / "s.png")
    assert scene_share(tmp_path / "s.png") == 0.0 < SCENE_MIN_SHARE


@pytest.mark.viewer
@pytest.mark.parametrize("shares, renders", [([0.0, 0.0, 0.3], 3), ([0.0, 0.2, 0.0], 2), ([0.0] * 5, 3)])
def test_a_screenshot_without_the_scene_is_taken_again(written, tmp_path, monkeypatch, shares, renders):
    from montecarlo.recording import viewer
    seen = iter(shares)
    calls = []
    monkeypatch.setattr(viewer, "scene_share", lambda png: calls.append(png) or next(seen))
    png = tmp_path / "episode.png"
    if not vulkan_icd_files():   # no render to judge
        with pytest.raises(ScreenshotUnavailable):
            screenshot(written[1]["rrd"], png, timeout=60)
        assert calls == [] and not png.exists()
        return
    assert screenshot(written[1]["rrd"], png, timeout=120) == png and png.is_file()
    assert len(calls) == renders   # each render was judged; the first with the scene drawn ends it
    assert not (tmp_path / "episode.part.png").exists()


@pytest.mark.viewer
def test_screenshot(written, tmp_path):
    rrd = written[1]["rrd"]
    png = tmp_path / "episode.png"
    if not vulkan_icd_files():
        t0 = time.monotonic()
        with pytest.raises(ScreenshotUnavailable):
            screenshot(rrd, png, timeout=60)
        assert time.monotonic() - t0 < 20.0
        return
    t0 = time.monotonic()
    screenshot(rrd, png, timeout=60, size="1600x900")
    elapsed = time.monotonic() - t0
    assert elapsed < 60.0
    img = png_pixels(png)
    assert img.shape[0] >= 900 and img.shape[1] >= 1600
    assert img.std() > 5.0, "blank screenshot"
    assert count_near(img, scene_mod.OBSTACLE_RGB) > 500, "obstacles not drawn"
    assert count_near(img, scene_mod.MARGIN_RGB) > 200, "safety margins not drawn"
    assert count_near(img, scene_mod.PLAN_RGB) > 200, "plan not drawn (temporal data missing)"
    # the episode collides at its last step only: the collision colour shows the screenshot is at the end
    assert count_near(img, scene_mod.COLLISION_RGB) > 200, "not at the last step"
    assert not (tmp_path / "episode.part.png").exists()


def test_screenshot_unavailable_is_quick(written, tmp_path, monkeypatch):
    """Without a Vulkan driver: refused at once, or the binary's own failure reported (never a hang)."""
    monkeypatch.setenv("VK_ICD_FILENAMES", str(tmp_path / "missing_icd.json"))
    monkeypatch.setenv("VK_DRIVER_FILES", str(tmp_path / "missing_icd.json"))
    for check in (True, False):
        t0 = time.monotonic()
        with pytest.raises(ScreenshotUnavailable) as exc:
            screenshot(written[1]["rrd"], tmp_path / "x.png", timeout=60, check_icd=check)
        assert time.monotonic() - t0 < 20.0
        assert "\n" not in str(exc.value) and str(exc.value)
    assert not list(tmp_path.glob("*.png"))


@pytest.mark.viewer
def test_screenshot_timeout_kills(written, tmp_path):
    t0 = time.monotonic()
    with pytest.raises(ScreenshotUnavailable, match="did not finish"):
        screenshot(written[1]["rrd"], tmp_path / "x.png", timeout=0.2, check_icd=False)
    assert time.monotonic() - t0 < 10.0
    assert not list(tmp_path.glob("*.png"))


# --------------------------------------------------------------------------- robustness
def test_optional_arrays_and_non_finite(tmp_path):
    """Steps without plan/prediction, NaN nees, a scenario without obstacles: still written and read."""
    sc = make_scenario()
    import dataclasses
    bare = dataclasses.replace(sc, obstacles=(), moving_obstacles=())
    ep = make_episode(sc, steps=4)
    for s in ep.steps:
        s.plan_states = s.plan_cov = s.obstacle_true = s.obstacle_mean = s.obstacle_cov = None
        s.nees = float("nan")
        s.state_margins = np.array([])
    ep.state_names = ()
    paths = record_episode(tmp_path, bare, ep)
    msgs, _, _ = read_mcap(paths["mcap"])
    assert len(msgs["/planner"]) == 4 and msgs["/planner"][0][3]["nees"] is None
    assert msgs["/margins"][0][3]["state"] == {}
    rows, static = rrd_columns(paths["rrd"])
    assert len(rows["/metrics/speed"]) == 4 and "/world/obstacles" not in static


def test_open_viewer_without_display(written, monkeypatch):
    from montecarlo.recording.viewer import open_viewer
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    res = open_viewer(written[1]["rrd"])
    if sys.platform.startswith("linux"):
        assert not res and res.reason and "\n" not in res.reason


def test_no_thread_leak(tmp_path, scenario):
    """Many episodes in one process (a campaign) must not pile up SDK threads."""
    if not os.path.isdir("/proc/self/task"):
        pytest.skip("thread count needs /proc")
    ep = make_episode(scenario, steps=3)
    record_episode(tmp_path, scenario, ep)
    before = len(os.listdir("/proc/self/task"))
    for i in range(5):
        ep.index = 100 + i
        record_episode(tmp_path, scenario, ep)
    assert len(os.listdir("/proc/self/task")) <= before + 2


def test_the_margins_plot_colours_are_not_scene_colours():
    """Each margin has its own colour in the plots (the viewer's defaults made an obstacle's margin and a
    control bound the same green), and none of them, nor any blend of one with the dark background,
    lies within the tolerance of a colour of the scene: the tests that count the scene's pixels stay right."""
    plot = scene_mod.STATE_MARGIN_RGBS + scene_mod.CONTROL_MARGIN_RGBS
    assert len(set(plot)) == len(plot)
    scene = [v for k, v in vars(scene_mod).items() if k.endswith("_RGB")]
    background = np.array([13, 13, 13])
    for rgb in plot:
        for a in np.linspace(0.05, 1.0, 400):
            blend = a * np.array(rgb) + (1.0 - a) * background
            near = [s for s in scene if np.all(np.abs(blend - np.array(s)) <= 12)]
            assert not near, (rgb, a, near)
