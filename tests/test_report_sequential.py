"""`cilqg report` of an until-settled campaign: the stopping rule in the verdicts, the "Sequential
test" section and its plot, all equal to the stored looks and to what ``cilqg validate
--until-settled --json`` printed; a fixed-n report says fixed n."""
import re
import shutil

import numpy as np
import pytest

from montecarlo import cli
from montecarlo.records import EPISODE_ERROR, EpisodeResult
from montecarlo.reporting import report
from montecarlo.reporting.data import load_campaign, sequential_state
from montecarlo.reporting.derived import sequential_track
from montecarlo.reporting.document import decided_text, undersampled_text
from montecarlo.reporting.sequential_plot import sequential_figure
from montecarlo.reporting.style import pyplot
from montecarlo.results.sequential import confidence_band, pair_counts
from montecarlo.results.store import Store
from montecarlo.runs.sequential import KEY, run_until_settled

pytestmark = pytest.mark.slow  # runs a sequential campaign

BATCH, MAX_EPISODES = 20, 60
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
SEQ_PLOT = f"{report.REPORT_DIRNAME}/{report.SEQUENTIAL_PLOT_FILES['sequential']}"


@pytest.fixture(scope="module")
def seq_run(small_scenario, tmp_path_factory):
    """``(run dir, the --json dict)`` of an until-settled CILQR campaign on the short scenario."""
    run = tmp_path_factory.mktemp("seqreport") / "run"
    res = run_until_settled(small_scenario, methods="cilqr", batch=BATCH, max_episodes=MAX_EPISODES, jobs=1,
                            out=str(run), progress=False)
    return run, res


@pytest.fixture(scope="module")
def seq_report(seq_run):
    run, _ = seq_run
    path = report.write_report(run, fmt="md", screenshots=False)
    return path.read_text(encoding="utf-8")


def _state(run):
    with Store(run, readonly=True) as st:
        return st.run_meta()[KEY]


def _section(text, i):
    """The markdown of section ``report.SECTIONS[i]`` (up to the next heading)."""
    start = text.index(f"\n## {report.SECTIONS[i]}\n")
    end = text.find("\n## ", start + 1)
    return text[start:end if end >= 0 else len(text)]


def _rows(section, first_header):
    """``(header cells, rows of cells)`` of the markdown table in ``section`` starting with ``first_header``."""
    lines = section.splitlines()
    start = next(i for i, ln in enumerate(lines) if ln.startswith(f"| {first_header} |"))
    cells = [[c.strip() for c in ln.strip().strip("|").split(" | ")] for ln in lines[start:] if ln.startswith("|")]
    return cells[0], cells[2:]


def test_the_verdicts_name_the_until_settled_rule_and_its_decision(seq_run, seq_report):
    run, res = seq_run
    ms = _state(run)["methods"]["cilqr"]
    s = res["methods"]["cilqr"]
    assert ms["decided_at_episode"] is not None                  # the short scenario settles within the budget
    head, rows = _rows(_section(seq_report, 0), "method")
    cell = dict(zip(head, rows[0]))
    assert cell["method"] == "`cilqr`"
    assert "until settled" in cell["stopping rule"] and "anytime-valid" in cell["stopping rule"]
    assert cell["decided at episode"] == str(ms["decided_at_episode"]) == str(s["stopping"]["decided_at_episode"])
    assert cell["under-sampled pairs"] == undersampled_text(s)
    assert str(s["verdict_detail"]["undersampled"]) in cell["under-sampled pairs"] \
        or cell["under-sampled pairs"] == f"all {s['verdict_detail']['pairs']}"
    # the numbers of `cilqg validate --until-settled --json`, over the episodes the test looked at
    assert int(cell["episodes"]) + int(cell["failed episodes"]) == ms["episodes"] == ms["decided_at_episode"]
    assert cell["verdict"] == f"**{s['verdict']}**" == f"**{ms['verdict']}**"
    ev = s["episode_violation"]
    assert cell["episode any-violation rate [95% interval]"].startswith(f"{ev['violations']}/{s['episodes']} = "
                                                                         f"{ev['rate']:.4f}")
    assert cell["its family-wise upper bound"].startswith(f"{s['verdict_detail']['worst_upper']:.4f} (anytime-valid")
    assert "until settled" in seq_report[:seq_report.index("\n## ")]     # the summary line says so


def test_the_sequential_section_equals_the_stored_looks(seq_run, seq_report):
    run, res = seq_run
    state = _state(run)
    ms = state["methods"]["cilqr"]
    hist = ms["history"]
    assert [h["n"] for h in hist] == list(range(BATCH, ms["decided_at_episode"] + 1, BATCH))
    sec = _section(seq_report, 1)
    assert report.SECTIONS[1] == "2. Sequential test"
    assert f"]({SEQ_PLOT})" in sec
    head, rows = _rows(sec, "method")
    cell = dict(zip(head, rows[0]))
    last = hist[-1]
    assert cell["looks"] == f"{len(hist)} (n = {', '.join(str(h['n']) for h in hist)})"
    assert cell["decided at episode"] == str(ms["decided_at_episode"])
    assert cell["worst pair at the last look"] == f"{last['worst'][1]} @ k={last['worst'][0]}"
    assert cell["its log M⁺"] == f"{last['worst_log_m_plus']:.2f}"
    assert cell["its violations / trials = rate"].endswith(f"= {last['worst_rate']:.4f}")
    vd = res["methods"]["cilqr"]["verdict_detail"]          # the test's own band at the decision
    assert cell["its anytime-valid band"] == f"[{vd['worst_lower']:.4f}, {vd['worst_upper']:.4f}]"
    assert f"log(m/α) = {state['threshold']:.3f}" in sec and f"m = {state['pairs']} pairs" in sec
    png = run / SEQ_PLOT
    assert png.read_bytes()[:8] == PNG_MAGIC and png.stat().st_size > 5000


def test_the_track_recomputes_each_look_from_the_store(seq_run):
    run, res = seq_run
    _, _, meta, data = load_campaign(run)
    state = sequential_state(meta)
    (md,) = data
    tr = sequential_track(md, state, meta["state_names"])
    hist = md.seq["history"]
    assert tr["n"].tolist() == [h["n"] for h in hist]
    assert tr["log_m_plus"].tolist() == [h["worst_log_m_plus"] for h in hist]
    assert np.allclose(tr["rate"], [h["worst_rate"] for h in hist], rtol=0, atol=1e-12)
    with Store(run, readonly=True) as st:
        a = st.arrays("cilqr")
    for j, h in enumerate(hist):                              # the band of each look, from its prefix
        sel = a["index"] < h["n"]
        counts, trials = pair_counts(a["episodes_ok"][sel], a["state_viol"][sel], a["valid"][sel])
        k, i = h["worst"][0], meta["state_names"].index(h["worst"][1])
        assert (tr["successes"][j], tr["trials"][j]) == (counts[k, i], trials[k])
        lo, hi = confidence_band(counts[k, i], trials[k], state["threshold"], tuple(state["prior"]))
        assert (tr["lower"][j], tr["upper"][j]) == (lo, hi)
        assert lo <= tr["rate"][j] <= hi
    vd = res["methods"]["cilqr"]["verdict_detail"]
    assert (tr["lower"][-1], tr["upper"][-1]) == pytest.approx((vd["worst_lower"], vd["worst_upper"]), abs=1e-9)


def _same(x, y):
    x, y = np.asarray(x, float), np.asarray(y, float)
    return x.shape == y.shape and np.allclose(x, y)


def test_the_plot_draws_the_stored_numbers(seq_run):
    run, _ = seq_run
    _, _, meta, data = load_campaign(run)
    state = sequential_state(meta)
    tracks = {md.name: sequential_track(md, state, meta["state_names"]) for md in data}
    fig = sequential_figure(data, tracks, state, meta["p"])
    try:
        top, bottom = fig.axes[:2] if fig.axes[0].get_ylabel() == "violation rate [-]" else fig.axes[1::-1]
        tr, dec = tracks["cilqr"], data[0].seq["decided_at_episode"]
        for ax in (top, bottom):                          # the decision line in both panels
            assert any(_same(ln.get_xdata(), [dec, dec]) for ln in ax.get_lines())
        assert any(_same(ln.get_ydata(), [1.0 - meta["p"]] * 2) for ln in top.get_lines())     # 1 - p
        assert any(_same(ln.get_ydata(), [state["threshold"]] * 2) for ln in bottom.get_lines())
        assert any(_same(ln.get_xdata(), tr["n"]) and _same(ln.get_ydata(), tr["rate"]) for ln in top.get_lines())
        lp = [ln for ln in bottom.get_lines() if "log M⁺" in ln.get_label()]
        assert len(lp) == 1 and _same(lp[0].get_ydata()[1:], tr["log_m_plus"])
        assert f"{data[0].seq['verdict']} at n = {dec}" in top.get_title()
    finally:
        pyplot().close(fig)


def test_episodes_after_the_last_look_are_left_out(seq_run, tmp_path):
    src, res = seq_run
    run = tmp_path / "run"
    shutil.copytree(src, run, ignore=shutil.ignore_patterns("report", "report-html", "report.*"))
    with Store(run) as st:
        st.write_episode(EpisodeResult(method="cilqr", index=MAX_EPISODES + 5, status=EPISODE_ERROR, error="boom"))
    text = report.write_report(run, fmt="html", screenshots=False).read_text(encoding="utf-8")
    assert "1 stored episode after the last look is left out" in text
    assert re.findall(r"<h2>(.*?)</h2>", text) == list(report.SECTIONS)
    html_plot = f"{report.PLOT_DIRNAMES['html']}/{report.SEQUENTIAL_PLOT_FILES['sequential']}"
    assert f'<img src="{html_plot}"' in text and (run / html_plot).is_file()
    s = res["methods"]["cilqr"]
    row = re.search(r"<tr><td><code>cilqr</code></td><td>(\d+)</td><td>(\d+)</td>", text)
    assert (int(row[1]), int(row[2])) == (s["episodes"], s["failed_episodes"])   # the failed one is not counted


def test_a_fixed_n_report_says_fixed_n(small_scenario, tmp_path, capsys):
    run = tmp_path / "run"
    assert cli.main(["validate", small_scenario, "--methods", "cilqr", "--episodes", "5", "--jobs", "1",
                     "--out", str(run), "--json"]) == 0
    capsys.readouterr()
    assert cli.main(["report", str(run), "--no-screenshots"]) == 0
    text = (run / "report.md").read_text(encoding="utf-8")
    head, rows = _rows(_section(text, 0), "method")
    cell = dict(zip(head, rows[0]))
    assert cell["stopping rule"] == "fixed n, Clopper–Pearson (exact)"
    assert cell["its family-wise upper bound"].endswith("(Šidák over 20 pairs)")
    # 5 episodes: no pair has the trials a zero count needs to show holds, and the cell says so
    assert cell["under-sampled pairs"] == "20 of 20 (< 296 trials)"
    sec = _section(text, 1)
    assert "Not applicable: fixed n" in sec and "![" not in sec
    assert len([b for b in sec.split("\n\n") if b.strip()]) == 2          # the heading and one line
    assert not (run / SEQ_PLOT).exists()


def test_decided_cell_of_an_unsettled_test():
    s = {"stopping": {"rule": "until-settled", "decided_at_episode": None}, "episodes": 58, "failed_episodes": 2,
         "verdict_detail": {"undersampled": 3, "pairs": 20, "undersampled_from_step": 7}}
    assert decided_text(s) == "not settled at 60"
    assert undersampled_text(s) == "3 of 20 (steps k ≥ 7)"
    s["stopping"] = {"rule": "fixed-n", "decided_at_episode": 60}
    s["verdict_detail"].update(undersampled=4, min_trials=296)
    assert decided_text(s) == "60 (fixed in advance)" and undersampled_text(s) == "4 of 20 (< 296 trials)"
    del s["verdict_detail"]["min_trials"]  # a summary from before the count was kept
    assert undersampled_text(s) == "—"
