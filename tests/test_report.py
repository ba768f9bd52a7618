"""`cilqg report`: built from the campaign store alone, numbers equal to `stats.summarize`, atomic."""
import re
import shutil

import numpy as np
import pytest

from montecarlo import cli
from montecarlo.reporting import report
from montecarlo.reporting.derived import calibration
from montecarlo.reporting.document import fmt_rate, verdict_text
from montecarlo.records import EPISODE_ERROR, EpisodeResult
from obstacle_views import check_obstacles_in_view
from montecarlo.results.stats import summarize
from montecarlo.results.stats import SUMMARIZE_KEYS
from montecarlo.results.store import Store
from scenarios.loader import load, loads

from conftest import SHORT_GAP

pytestmark = pytest.mark.slow  # runs a campaign and builds reports

SCENARIO = SHORT_GAP + "[episode]\nsteps = 8\n"
METHODS = ("cilqg", "cilqr")
EPISODES = 6
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
_VALIDATE_JSON = {}


@pytest.fixture(scope="module")
def campaign(tmp_path_factory):
    from montecarlo.runs.campaign import run_campaign
    root = tmp_path_factory.mktemp("report")
    toml = root / "report-test.toml"
    toml.write_text(SCENARIO)
    run = root / "run"
    res = run_campaign(str(toml), methods=",".join(METHODS), episodes=EPISODES, jobs=1, seed=5, out=str(run),
                       progress=False, argv=["cilqg", "validate", str(toml), "--episodes", str(EPISODES)])
    _VALIDATE_JSON[run] = res   # what `cilqg validate --json` printed
    return run


@pytest.fixture(scope="module")
def md_report(campaign):
    path = report.write_report(campaign, fmt="md", screenshots=False)
    return path, path.read_text(encoding="utf-8")


def _summaries(run):
    with Store(run) as st:
        meta = st.run_meta()
        out = {}
        for m in st.methods():
            a = st.arrays(m)
            out[m] = (summarize(**{k: a[k] for k in SUMMARIZE_KEYS}, p=meta["p"], state_names=meta["state_names"]),
                      st.episode_rows(m))
    return meta, out


def _table_rows(text, first_header):
    """Rows (lists of cells) of the markdown table whose first header cell is ``first_header``."""
    lines = text.splitlines()
    start = next(i for i, ln in enumerate(lines) if ln.startswith(f"| {first_header} |"))
    rows = []
    for ln in lines[start + 2:]:
        if not ln.startswith("|"):
            break
        rows.append([c.strip() for c in ln.strip().strip("|").split(" | ")])
    return lines[start], rows


def _images(text, fmt="md"):
    pat = r"!\[[^\]]*\]\(([^)]+)\)" if fmt == "md" else r'<img src="([^"]+)"'
    return re.findall(pat, text)


def test_every_section_and_the_store_numbers(campaign, md_report):
    path, text = md_report
    assert path == campaign / "report.md"
    for heading in report.SECTIONS:
        assert f"\n## {heading}\n" in text, heading
    meta, sums = _summaries(campaign)
    assert set(sums) == set(METHODS)
    for m, (s, _) in sums.items():   # the same numbers as `cilqg validate --json`
        v = _VALIDATE_JSON[campaign]["methods"][m]
        assert (v["episode_violation"], v["verdict"], v["step_violation"]) == \
            (s["episode_violation"], s["verdict"], s["step_violation"])
    header, rows = _table_rows(text, "method")
    assert "verdict" in header
    by_method = {r[0].strip("`"): r for r in rows}
    for m, (s, erows) in sums.items():
        cells = by_method[m]
        assert int(cells[1]) == s["episodes"] == len(erows) - s["failed_episodes"] == EPISODES
        assert int(cells[2]) == s["failed_episodes"] == sum(r["status"] != "ok" for r in erows)
        ev = s["episode_violation"]
        k = sum(bool(r["any_violation"]) for r in erows if r["status"] == "ok")
        assert cells[3] == fmt_rate(k, s["episodes"], ev["rate"], ev["lower95"], ev["upper95"])
        assert cells[3].startswith(f"{k}/{EPISODES} = {ev['rate']:.4f}")
        assert cells[4] == f"{s['time_average_violation']:.4f}"
        assert cells[6] == f"{s['step_violation']['max_rate_upper95']:.4f}"
        assert cells[7].startswith(f"{s['verdict_detail']['worst_upper']:.4f}")
        assert cells[8] == f"{s['collision_rate']:.4f}"
        assert cells[9] == f"{s['control_violation_rate']:.4f}"
        assert cells[10] == f"**{verdict_text(s)}**"
        assert s["verdict"] in cells[10]
    # run parameters: reproducible from the report
    for key in ("scenario_name", "scenario_sha256", "seed", "package_version", "created"):
        assert str(meta[key]) in text, key
    assert "--episodes 6" in text
    assert "matches the stored scenario text" in text
    # solve-time table: the same percentiles as the summary
    _, srows = _table_rows(text, "method | replans | p50 [ms]")
    for r in srows:
        s = sums[r[0].strip("`")][0]
        assert r[2] == f"{s['solve_ms']['p50']:.3f}" and r[5] == f"{s['solve_ms']['max']:.3f}"
    # ... taken with how many workers at once: the campaign ran in-process
    assert meta["workers"] == 1 and meta["backend"] == "in-process"
    assert f"Timed with 1 worker process at once (this run) on a {meta['machine']['cpu_count']}-core machine." \
        in text and "| workers at once (run / each resume) | 1 |" in text


def test_plots_referenced_exist_and_are_pngs(campaign, md_report):
    _, text = md_report
    imgs = _images(text)
    expected = {f"{report.REPORT_DIRNAME}/{name}" for name in report.PLOT_FILES.values()}
    assert expected <= set(imgs)
    for rel in imgs:
        f = campaign / rel
        assert f.is_file(), rel
        assert f.stat().st_size > 5000, rel
        assert f.read_bytes()[:8] == PNG_MAGIC, rel
    # nothing temporary left behind
    assert not [p.name for p in campaign.iterdir() if p.name.startswith(".")]


def test_html_via_the_cli(campaign, md_report, capsys):
    md_plots = {f.name: f.stat().st_mtime_ns for f in (campaign / report.REPORT_DIRNAME).iterdir()}
    rc = cli.main(["report", str(campaign), "--format", "html", "--no-screenshots"])
    assert rc == 0
    html = (campaign / "report.html").read_text(encoding="utf-8")
    assert capsys.readouterr().out.strip().endswith("report.html")
    assert html.startswith("<!DOCTYPE html>") and html.rstrip().endswith("</html>")
    for heading in report.SECTIONS:
        assert f"<h2>{heading}</h2>" in html, heading
    imgs = _images(html, "html")
    assert len(imgs) >= len(report.PLOT_FILES)
    for rel in imgs:
        assert not rel.startswith(("/", "http")), rel        # relative, nothing fetched from elsewhere
        assert (campaign / rel).stat().st_size > 5000
    assert "<link" not in html and "<script" not in html
    assert all(rel.startswith(f"{report.PLOT_DIRNAMES['html']}/") for rel in imgs)
    # the markdown report is still there, and its pictures (screenshots too) untouched
    assert (campaign / "report.md").is_file()
    assert {f.name: f.stat().st_mtime_ns for f in (campaign / report.REPORT_DIRNAME).iterdir()} == md_plots


@pytest.mark.parametrize("kind", ["missing", "empty", "file"])
def test_bad_dir_exits_2_with_one_line_and_writes_nothing(tmp_path, capsys, kind):
    target = tmp_path / "target"
    if kind == "empty":
        target.mkdir()
    elif kind == "file":
        target.write_text("not a run directory")
    before = sorted(p.name for p in tmp_path.rglob("*"))
    rc = cli.main(["report", str(target)])
    err = capsys.readouterr().err
    assert rc == 2
    assert err.startswith("cilqg: error: ") and err.count("\n") == 1, err
    assert sorted(p.name for p in tmp_path.rglob("*")) == before


def test_failed_episodes_are_counted_and_reported(campaign, tmp_path):
    run = tmp_path / "run"
    shutil.copytree(campaign, run, ignore=shutil.ignore_patterns("report", "report-html", "report.*"))
    with Store(run) as st:
        st.write_episode(EpisodeResult(method="cilqr", index=EPISODES, status=EPISODE_ERROR, error="Traceback\nboom"))
    path = report.write_report(run, screenshots=False)
    _, rows = _table_rows(path.read_text(encoding="utf-8"), "method")
    cells = {r[0].strip("`"): r for r in rows}
    assert (cells["cilqr"][1], cells["cilqr"][2]) == (str(EPISODES), "1")
    assert (cells["cilqg"][1], cells["cilqg"][2]) == (str(EPISODES), "0")


def test_calibration_of_a_calibrated_prediction():
    rng = np.random.default_rng(0)
    E, K = 3000, 3
    P = np.array([[0.04, 0.01], [0.01, 0.09]])
    L = np.linalg.cholesky(P)
    pred = rng.normal(size=(E, K, 2))
    true = np.zeros((E, K, 4))
    true[..., :2] = pred + rng.normal(size=(E, K, 2)) @ L.T
    true[..., 3] = rng.uniform(-np.pi, np.pi, size=(E, K))
    valid = np.ones((E, K), bool)
    valid[:, 0] = False
    a = {"episodes_ok": np.ones(E, bool), "valid": valid, "true_state": true, "pred_mean": pred,
         "pred_cov": np.broadcast_to(P, (E, K, 2, 2)).copy()}
    c = calibration(a)
    assert c["n"] == E * (K - 1)
    assert 1.9 < c["mean"] < 2.1
    assert abs(c["along"]["ratio"] - 1) < 0.1 and abs(c["across"]["ratio"] - 1) < 0.1
    assert list(c["per_step_n"]) == [0, E, E]
    # no covariance (a deterministic planner): nothing to calibrate
    a["pred_cov"] = np.zeros((E, K, 2, 2))
    assert calibration(a)["n"] == 0


# --------------------------------------------------------------------------- a reviewer's reading order
def _positions(text, needles):
    return [text.index(n) for n in needles]


def test_verdicts_and_the_key_plot_come_first_md(campaign, md_report):
    _, text = md_report
    headings = [ln[3:] for ln in text.splitlines() if ln.startswith("## ")]
    assert headings == list(report.SECTIONS)                      # every section, in the order of SECTIONS
    assert "Verdicts" in report.SECTIONS[0] and "Run parameters" in report.SECTIONS[-1]
    verdicts = text.index("| method | episodes | failed episodes |")
    key_plot = text.index(f"]({report.REPORT_DIRNAME}/{report.PLOT_FILES['violation']})")
    params = text.index("| parameter | value |")
    others = [text.index(f"]({report.REPORT_DIRNAME}/{name})") for key, name in report.PLOT_FILES.items()
              if key != "violation"]
    assert text.index(f"## {report.SECTIONS[0]}") < verdicts < key_plot < min(others + [params])
    # nothing but the title and one summary paragraph before the verdicts
    assert len([b for b in text[:verdicts].split("\n\n") if b.strip()]) == 3


def test_the_scenario_text_is_folded_away(campaign, md_report):
    _, text = md_report
    with Store(campaign, readonly=True) as st:
        scenario_text = st.run_meta()["scenario_text"]
    start, end = text.index("<details>"), text.index("</details>") + len("</details>")
    assert text.index("<summary>") > start and scenario_text.strip() in text[start:end]
    assert text.count(scenario_text.strip()) == 1                 # nowhere else
    assert start > text.index(f"## {report.SECTIONS[-1]}")        # at the end, with the run parameters
    assert "\n\n```\n" in text[start:end] and "```\n\n</details>" in text[start:end]   # GitHub renders the fence


def test_html_leads_with_the_verdicts_and_folds_the_scenario(campaign):
    import html as _html
    path = report.write_report(campaign, fmt="html", screenshots=False)
    text = path.read_text(encoding="utf-8")
    assert re.findall(r"<h2>(.*?)</h2>", text) == list(report.SECTIONS)
    first_table = text.index("<table>")
    assert "verdict</th>" in text[first_table:text.index("</table>")]   # the first table is the verdicts'
    imgs = _images(text, "html")
    assert imgs[0] == f"{report.PLOT_DIRNAMES['html']}/{report.PLOT_FILES['violation']}"
    assert text.index("<thead><tr><th>parameter</th>") > text.index(f'<img src="{imgs[1]}"')
    with Store(campaign, readonly=True) as st:
        scenario_text = st.run_meta()["scenario_text"]
    block = text[text.index("<details>"):text.index("</details>")]
    assert "<summary>" in block and _html.escape(scenario_text) in block
    assert text.count(_html.escape(scenario_text.strip())) == 1


# --------------------------------------------------------------------------- counts, not rates
def test_per_step_counts_come_from_the_store(campaign):
    from montecarlo.reporting.derived import per_step_band
    from montecarlo.results.stats import clopper_pearson
    meta, sums = _summaries(campaign)
    with Store(campaign, readonly=True) as st:
        arrays = {m: st.arrays(m) for m in sums}
    for m, (s, erows) in sums.items():
        a = arrays[m]
        ok = a["episodes_ok"]
        counts = (a["state_viol"] & a["valid"][:, :, None])[ok].sum(axis=0)     # (K, C)
        trials = a["valid"][ok].sum(axis=0)
        ps = s["per_step"]
        assert ps["trials"] == trials.tolist()
        assert ps["violations"] == [int(c.max()) if n else 0 for c, n in zip(counts, trials)]
        for k, n in enumerate(trials):
            if n:
                assert ps["violation_rate"][k] == ps["violations"][k] / n
        n, rate, lo, hi, _ = per_step_band(s)
        has = n > 0
        ref_lo, ref_hi = clopper_pearson(np.array(ps["violations"], float), n, 0.95, "two")
        assert np.array_equal(lo[has], ref_lo[has]) and np.array_equal(hi[has], ref_hi[has])
        ev = s["episode_violation"]
        assert ev["violations"] == sum(bool(r["any_violation"]) for r in erows if r["status"] == "ok")


def test_the_fan_shows_every_obstacle_whole(campaign):
    from montecarlo.reporting.data import load_campaign, stored_scenario
    from montecarlo.reporting.fan import fan_figure
    from montecarlo.reporting.style import pyplot
    _, _, meta, data = load_campaign(campaign)
    scenario = stored_scenario(meta)
    fig = fan_figure(data, scenario)
    try:
        assert len(check_obstacles_in_view(fig, len(scenario.obstacles))) == len(data) == len(METHODS)
    finally:
        pyplot().close(fig)


def test_spaced_labels_keeps_each_label_that_overlaps_none_kept():
    from matplotlib.transforms import Bbox
    from montecarlo.reporting.fan import spaced_labels
    row = [Bbox.from_bounds(10.0 * i, 0.0, 14.0, 9.0) for i in range(7)]   # each overlaps the next
    assert spaced_labels(row) == [0, 2, 4, 6]
    back = row + [Bbox.from_bounds(5.0, 4.0, 14.0, 9.0)]                  # a path turning back over label 0
    assert spaced_labels(back) == [0, 2, 4, 6]
    apart = [Bbox.from_bounds(20.0 * i, 0.0, 14.0, 9.0) for i in range(4)]
    assert spaced_labels(apart) == [0, 1, 2, 3] and spaced_labels([]) == []


def test_the_fan_labels_of_a_slow_moving_obstacle_do_not_pile_up(campaign):
    """A slow moving obstacle (0.3 or 0.05 m/s) passes 0.6 or 0.1 m between its 2-s squares, under a
    label's width in a zoomed-out panel: the labels were drawn on top of each other; now no two overlap,
    and a fast one (4 m/s) keeps every label."""
    from montecarlo.reporting.data import load_campaign
    from montecarlo.reporting.fan import fan_figure
    from montecarlo.reporting.style import pyplot
    _, _, _, data = load_campaign(campaign)
    for speed in ("0.3", "0.05", "4.0"):
        scenario = loads(load("dynamic").text.replace("speed = 4.0 ", f"speed = {speed} "))
        assert scenario.moving_obstacles[0].speed == float(speed)
        squares = len(np.arange(0.0, scenario.dt * scenario.episode_steps + 1e-9, 2.0))
        fig = fan_figure(data[:1], scenario)
        try:
            fig.canvas.draw()
            ax = fig.axes[0]
            labels = [t for t in ax.texts if t.get_text().endswith(" s")]
            boxes = [t.get_window_extent() for t in labels]
            assert labels and labels[0].get_text() == "0 s", speed
            for i, a in enumerate(boxes):
                for b in boxes[i + 1:]:
                    assert not a.overlaps(b), (speed, a, b)
            if speed == "4.0":     # 8 m apart: every square keeps its label
                assert len(boxes) == squares
            elif speed == "0.05":  # 0.1 m apart: most lose theirs
                assert len(boxes) < squares / 2
        finally:
            pyplot().close(fig)


def test_the_violations_by_replan_plot_stacks_every_violated_step_once(campaign):
    from montecarlo.reporting.data import load_campaign
    from montecarlo.reporting.plots import by_replan_per_step
    _, _, _, data = load_campaign(campaign)
    for md in data:
        trials, counts = by_replan_per_step(md)
        sel = md.ok[:, None] & md.a["valid"]
        assert list(trials) == list(sel.sum(axis=0))
        assert set(counts) == set(md.a["status"][sel].tolist())
        assert list(sum(counts.values())) == list((sel & md.a["state_viol"].any(axis=2)).sum(axis=0))


def test_the_violations_by_replan_table_comes_from_the_stored_statuses(campaign, md_report):
    from montecarlo.reporting.derived import risk_by_replan
    from montecarlo.reporting.data import stored_scenario
    _, text = md_report
    header, rows = _table_rows(text, "method | replan status | steps")
    assert {r[0].strip("`") for r in rows} == set(METHODS)   # CILQR too, with what its steps were
    with Store(campaign) as st:
        obstacles = stored_scenario(st.run_meta()).obstacles
        by = {m: risk_by_replan(st.arrays(m), obstacles) for m in METHODS}
        a = st.arrays("cilqr")
    mine = [r for r in rows if r[0] == "`cilqg`"]
    assert [r[1].strip("`") for r in mine] == list(by["cilqg"])
    seen = sum(v["observed"] for v in by["cilqg"].values())
    for r in mine:
        v = by["cilqg"][r[1].strip("`")]
        assert r[2].startswith(f"{v['steps']} (") and int(r[3]) == v["observed"] and r[4] == f"{v['predicted']:.1f}"
        assert r[6] == (f"{v['observed'] / seen:.1%}" if seen else "—")
    # CILQR's plans carry no belief: its rows count its steps and violations, and expect nothing
    theirs = [r for r in rows if r[0] == "`cilqr`"]
    assert theirs and all(r[4] == "—" and r[5] == "—" for r in theirs)
    sel = a["valid"] & a["episodes_ok"][:, None]
    assert sum(int(r[2].split(" ")[0]) for r in theirs) == int(sel.sum())
    assert sum(int(r[3]) for r in theirs) == int((sel & a["state_viol"].any(axis=2)).sum())


def test_the_expected_violations_table_comes_from_the_stored_predictions(campaign, md_report):
    from montecarlo.reporting.derived import predicted_risk
    from montecarlo.reporting.data import stored_scenario
    _, text = md_report
    header, rows = _table_rows(text, "method | constraint | violations observed")
    with Store(campaign) as st:
        meta = st.run_meta()
        obstacles = stored_scenario(meta).obstacles
        expected = {m: predicted_risk(st.arrays(m), obstacles) for m in st.methods()}
    # CILQR predicts no covariance: only CILQG has rows, one per static obstacle
    assert {r[0].strip("`") for r in rows} == {"cilqg"} and len(rows) == len(obstacles)
    for r in rows:
        risk = expected["cilqg"][int(r[1].removeprefix("obstacle"))]
        assert int(r[2]) == risk["observed"] and r[3] == f"{risk['predicted']:.1f}"


def test_the_solve_times_say_how_many_workers_ran_at_once():
    from montecarlo.reporting.document import timed_with_text as _timed_with
    two = {"workers": 2, "backend": "loky", "machine": {"cpu_count": 2},
           "resumes": [{"workers": 1, "backend": "loky"}]}
    text = _timed_with(two)
    assert text.startswith("Timed with 2 / 1 worker processes at once (this run and its 1 resume) "
                           "on a 2-core machine.") and "slow each other's solves" in text
    ones = {"workers": 1, "machine": {"cpu_count": 2}, "resumes": [{"workers": 1}, {"workers": 1}]}
    assert _timed_with(ones) == "Timed with 1 worker process at once (this run and its 2 resumes) on a 2-core machine."
    old = {"machine": {"cpu_count": 2}, "resumes": [{"workers": 2}]}   # an old store, resumed
    assert _timed_with(old).startswith("Timed with ? / 2 worker processes at once (this run and its 1 resume; "
                                       "? = not recorded) on a 2-core machine.")
    assert "Dask cluster" in _timed_with({"workers": 3, "backend": "dask", "machine": {"cpu_count": 2}})
    assert _timed_with({"machine": {"cpu_count": 2}}).startswith("The store does not say how many workers")


@pytest.mark.parametrize("plot", ["plot_violation", "plot_by_replan", "plot_worst", "plot_solve", "plot_calibration"])
def test_the_legends_cover_no_data(campaign, tmp_path, monkeypatch, plot):
    """Each panel's legend lies below its axes, inside the picture: drawn inside them, it covered
    the interval bands and bounds, which reach the top wherever few episodes reach a step, a worst
    episode's curve where it crosses g = 0, the paper's line, the calibrated level."""
    from montecarlo.reporting import plots
    from montecarlo.reporting.data import load_campaign
    from montecarlo.reporting.derived import calibration as calibrations
    from montecarlo.reporting.derived import worst_episodes
    from montecarlo.reporting.style import pyplot
    _, _, meta, data = load_campaign(campaign)
    p, dt = meta["p"], meta["dt"]
    args = {"plot_violation": (data, p, dt), "plot_by_replan": (data, p, dt),
            "plot_worst": (data, {md.name: worst_episodes(md) for md in data}, dt),
            "plot_solve": (data, (5.56, 0.93)),
            "plot_calibration": (data, {md.name: calibrations(md.a) for md in data}, dt, p)}[plot]
    seen = []

    def keep(fig, path, dpi):
        fig.canvas.draw()
        for ax in fig.axes:
            leg = ax.get_legend()
            if leg is not None:
                box, axes_box = leg.get_window_extent(), ax.get_window_extent()
                seen.append((box.y1 <= axes_box.y0, box.y0 >= 0 and box.x0 >= 0 and box.x1 <= fig.bbox.x1))
        pyplot().close(fig)
        return path

    monkeypatch.setattr(plots, "save_png", keep)
    getattr(plots, plot)(*args, tmp_path / "plot.png")
    panels = {"plot_solve": 1, "plot_calibration": 2}.get(plot, len(data))
    assert len(seen) == panels and all(below and inside for below, inside in seen), seen
