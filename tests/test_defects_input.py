"""Bad input at the command line: malformed scenario files and bad flags, replay from anywhere.

Every bad input ends in exit status 2, exactly one line on stderr that names the field or the
flag, and nothing written (neither in the ``--out`` folder nor in the working directory).  The
command line runs in-process (`montecarlo.cli.main`); a warning would be one more line a user sees,
so warnings count as stderr lines here.
"""
import json
import re
import shutil
import subprocess
import sys
import warnings
from pathlib import Path

import pytest

from montecarlo import cli
from montecarlo.recording.viewer import vulkan_icd_files
from scenarios.loader import BUILTIN_DIR

TWO_STATIC = (BUILTIN_DIR / "two-static.toml").read_text()


def run_cli(argv, capsys):
    """``(exit status, stdout, stderr lines)`` of ``cilqg argv``; each warning is one more stderr line."""
    capsys.readouterr()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        rc = cli.main([str(a) for a in argv])
    out, err = capsys.readouterr()
    lines = [line for line in err.splitlines() if line.strip()]
    lines += [f"{w.category.__name__}: {w.message}" for w in caught]
    return rc, out, lines


def assert_one_line_error(rc, lines, expected):
    assert rc == 2, lines
    assert len(lines) == 1, lines
    assert lines[0].startswith("cilqg: error: ") and not lines[0].startswith("cilqg: error: cilqg"), lines[0]
    assert expected in lines[0], lines[0]


def mutate(old, new, text=TWO_STATIC):
    assert text.count(old) == 1, old
    return text.replace(old, new)


@pytest.fixture
def empty_cwd(tmp_path, monkeypatch):
    """An empty working directory (it must stay empty)."""
    cwd = tmp_path / "cwd"
    cwd.mkdir()
    monkeypatch.chdir(cwd)
    return cwd


# ----------------------------------------------------------------------------- malformed scenarios
VERTS = "vertices = [[25.0, 3.3], [31.0, 3.3], [31.0, 7.0], [25.0, 7.0]]"

# (id, file contents (str: UTF-8 text, bytes: as is, None: a directory), text the error line must hold)
MALFORMED = [
    ("missing-field", mutate("dt = 0.2 ", "# dt = 0.2 "), "dt: missing"),
    ("missing-table", mutate("[vehicle]", "[vehicle_]"), "vehicle_"),
    ("wrong-type", mutate("horizon = 50 ", 'horizon = "50" '), "horizon: expected an integer"),
    ("float-for-int", mutate("horizon = 50 ", "horizon = 50.0 "), "horizon: expected an integer"),
    ("nan", mutate("dt = 0.2 ", "dt = nan "), "dt: must be finite"),
    ("inf", mutate("p = 0.98 ", "p = inf "), "p: must be finite"),
    ("negative", mutate("wheelbase = 2.5 ", "wheelbase = -2.5 "), "vehicle.wheelbase"),
    ("negative-std", mutate("actuator_std = [0.3, 0.02]", "actuator_std = [-0.3, 0.02]"), "noise.actuator_std"),
    ("p-half", mutate("p = 0.98 ", "p = 0.5 "), "p: must be in (0.5, 1)"),
    ("p-below-half", mutate("p = 0.98 ", "p = 0.3 "), "p: must be in (0.5, 1)"),
    ("p-one", mutate("p = 0.98 ", "p = 1.0 "), "p: must be in (0.5, 1)"),
    ("p-above-one", mutate("p = 0.98 ", "p = 1.5 "), "p: must be in (0.5, 1)"),
    ("empty-vertex-list", mutate(VERTS, "vertices = []"), "obstacles[0].vertices"),
    ("empty-obstacle-table", TWO_STATIC + "\n[[obstacles]]\n", "obstacles[2].vertices: missing"),
    ("non-convex", mutate(VERTS, "vertices = [[25.0, 3.3], [31.0, 3.3], [28.0, 4.0], [31.0, 7.0], [25.0, 7.0]]"),
     "obstacles[0].vertices: polygon is not strictly convex"),
    ("bom-then-error", b"\xef\xbb\xbf" + mutate("p = 0.98 ", "p = 2.0 ").encode(), "p: must be in (0.5, 1)"),
    ("directory", None, "is a directory"),
    ("binary-garbage", bytes(range(256)) * 4, "not UTF-8"),
    ("binary-valid-utf8", b"\x00\x01\x02\x7f garbage \x03", "toml: line 1"),
    ("non-utf8", mutate('name = "two-static"', 'name = "caf\xe9"').encode("latin-1"), "not UTF-8"),
    ("huge-std", mutate("actuator_std = [0.3, 0.02]", "actuator_std = [1e200, 0.02]"), "noise.actuator_std"),
    ("huge-horizon", mutate("horizon = 50 ", "horizon = 1000000000 "), "horizon: must be in [2, 1000]"),
    ("huge-integer", mutate("steps = 60 ", "steps = 99999999999999999999 "), "episode.steps"),
    ("huge-dt", mutate("dt = 0.2 ", "dt = 1e300 "), "dt: must be in"),
    ("huge-coordinate", mutate("[200.0, 0.0]", "[1e300, 0.0]"), "reference.points"),
    ("duplicate-key", mutate("dt = 0.2 ", "dt = 0.2\ndt = 0.3\n"),
     "toml: line 8, column 9: Cannot overwrite a value ('dt' is given twice)"),
    ("duplicate-table", TWO_STATIC + "\n[vehicle]\nwheelbase = 3.0\n", "toml: line"),
    ("unknown-key", mutate("[noise]", "[nosie]"), "nosie: unknown key"),
    ("empty-file", "", "name: missing"),
    ("toml-syntax", mutate("horizon = 50 ", "horizon = "), "toml: line"),
]


@pytest.fixture
def scenario_file(tmp_path, request):
    """The malformed scenario of the test's ``case`` parameter, written outside the working directory."""
    _, contents, _ = request.param
    folder = tmp_path / "scenarios"
    folder.mkdir()
    path = folder / "bad.toml"
    if contents is None:
        path.mkdir()
    elif isinstance(contents, bytes):
        path.write_bytes(contents)
    else:
        path.write_text(contents, encoding="utf-8")
    return path


COMMANDS = {
    "check": lambda f, out: ["check", f],
    "plan": lambda f, out: ["plan", f],
    "validate": lambda f, out: ["validate", f, "--episodes", "1", "--jobs", "1", "--out", out],
}


@pytest.mark.parametrize("command", list(COMMANDS))
@pytest.mark.parametrize("scenario_file, expected", [pytest.param(c, c[2], id=c[0]) for c in MALFORMED],
                         indirect=["scenario_file"])
def test_malformed_scenario(command, scenario_file, expected, empty_cwd, tmp_path, capsys):
    out = tmp_path / "out"
    rc, stdout, lines = run_cli(COMMANDS[command](scenario_file, out), capsys)
    assert_one_line_error(rc, lines, expected)
    assert stdout == ""
    assert not out.exists(), "nothing may be written for a bad scenario"
    assert list(empty_cwd.iterdir()) == []


@pytest.mark.parametrize("name", ["missing.toml", "sub/missing.toml", "two-statik"])
@pytest.mark.parametrize("command", list(COMMANDS))
def test_missing_scenario(command, name, empty_cwd, tmp_path, capsys):
    out = tmp_path / "out"
    rc, _, lines = run_cli(COMMANDS[command](name, out), capsys)
    assert_one_line_error(rc, lines, "scenario: ")
    assert ("did you mean 'two-static'" in lines[0]) if name == "two-statik" else ("no such scenario file" in lines[0])
    assert not out.exists() and list(empty_cwd.iterdir()) == []


def test_scenario_with_byte_order_mark_checks_ok(tmp_path, capsys):
    path = tmp_path / "bom.toml"
    path.write_bytes(b"\xef\xbb\xbf" + TWO_STATIC.encode())
    rc, out, lines = run_cli(["check", path], capsys)
    assert (rc, lines) == (0, []) and ": ok (two-static" in out


def test_scenario_at_every_noise_limit_plans_and_validates(tmp_path, capsys):
    """What `check` accepts must plan and run: every noise at its limit, at once (before the limits,
    a std of 1e200 passed `check`, `plan` divided by zero and every `validate` episode failed)."""
    text = TWO_STATIC
    for old, new in [("actuator_std = [0.3, 0.02]", "actuator_std = [100.0, 10.0]"),
                     ("measurement_std = [0.1, 0.1, 0.05, 0.02]", "measurement_std = [10.0, 10.0, 10.0, 10.0]"),
                     ("measurement_floor = 1e-6", "measurement_floor = 1e6"),
                     ("std = [0.1, 0.1, 0.1, 0.01]", "std = [1000.0, 1000.0, 100.0, 3.141592653589793]"),
                     ("horizon = 50 ", "horizon = 20 "), ("steps = 60 ", "steps = 4 ")]:
        text = mutate(old, new, text)
    path = tmp_path / "noisy.toml"
    path.write_text(text)
    for argv in (["check", path], ["plan", path, "--json"]):
        rc, out, lines = run_cli(argv, capsys)
        assert (rc, lines) == (0, []) and out
    rc, out, lines = run_cli(["validate", path, "--methods", "cilqg,cilqr", "--episodes", "1", "--jobs", "1",
                              "--out", tmp_path / "run", "--json"], capsys)
    # the one stderr line is the campaign's announcement of where its run folder is
    assert rc == 0 and len(lines) == 1 and lines[0].startswith("validate ") and str(tmp_path / "run") in lines[0]
    summary = json.loads(out)
    assert {m: s["failed_episodes"] for m, s in summary["methods"].items()} == {"cilqg": 0, "cilqr": 0}


# ----------------------------------------------------------------------------- bad flags
VALIDATE = ["validate", "two-static", "--episodes", "1", "--jobs", "1"]
RECORD = ["record", "two-static", "--method", "cilqr", "--episode", "0", "--seed", "0"]

# (id, argv (OUT: the --out folder, FILE: an existing file), text the error line must hold)
BAD_FLAGS = [
    *[(f"{c}-unknown-flag", [c, *a, "--bogus"], f"{c}: unrecognized arguments: --bogus") for c, a in [
        ("scenarios", []), ("check", ["two-static"]), ("plan", ["two-static"]), ("figures", []), ("bench", []),
        ("profile", ["two-static"]), ("validate", ["two-static"]), ("record", RECORD[1:]), ("replay", ["OUT"]),
        ("report", ["OUT"])]],
    ("check-no-file", ["check"], "check: the following arguments are required: file"),
    ("validate-no-scenario", ["validate"], "validate: the following arguments are required: scenario"),
    ("validate-episodes-0", VALIDATE + ["--episodes", "0"], "--episodes"),
    ("validate-episodes-negative", VALIDATE + ["--episodes", "-3"], "--episodes"),
    ("validate-episodes-abc", VALIDATE + ["--episodes", "abc"], "argument --episodes: invalid int value: 'abc'"),
    ("validate-episodes-float", VALIDATE + ["--episodes", "1.5"], "argument --episodes"),
    ("validate-jobs-0", VALIDATE + ["--jobs", "0"], "--jobs"),
    ("validate-jobs-negative", VALIDATE + ["--jobs", "-2"], "--jobs"),
    ("validate-jobs-abc", VALIDATE + ["--jobs", "abc"], "argument --jobs"),
    ("validate-seed-negative", VALIDATE + ["--seed", "-1"], "--seed"),
    ("validate-seed-abc", VALIDATE + ["--seed", "abc"], "argument --seed"),
    ("validate-methods-unknown", VALIDATE + ["--methods", "nope"], "--methods: unknown method 'nope'"),
    ("validate-methods-empty", VALIDATE + ["--methods", ","], "--methods: no method given"),
    ("validate-methods-empty-name", VALIDATE + ["--methods", "cilqg,,"],
     "--methods: an empty method name in 'cilqg,,'"),
    ("validate-log-sample-0", VALIDATE + ["--log", "sample:0"], "--log"),
    ("validate-log-sample-abc", VALIDATE + ["--log", "sample:abc"], "--log"),
    ("validate-log-unknown", VALIDATE + ["--log", "sometimes"], "--log"),
    ("validate-backend", VALIDATE + ["--backend", "x"], "argument --backend: invalid choice: 'x'"),
    ("validate-scheduler-without-dask", VALIDATE + ["--scheduler", "tcp://127.0.0.1:1"], "--scheduler"),
    ("validate-resume-nothing", VALIDATE + ["--resume", "--out", "OUT"], "--resume"),
    ("validate-out-is-a-file", VALIDATE + ["--out", "FILE"], "--out"),
    ("validate-out-under-a-file", VALIDATE + ["--out", "FILE/run"], "--out"),
    ("validate-log-sample-negative", VALIDATE + ["--log", "sample:-1"], "--log"),
    ("check-two-files", ["check", "two-static", "dynamic"], "check: unrecognized arguments: dynamic"),
    ("plan-method-empty", ["plan", "two-static", "--method", ""], "--method: no method given"),
    ("plan-method-unknown", ["plan", "two-static", "--method", "nope"], "--method: unknown method 'nope'"),
    ("plan-two-methods", ["plan", "two-static", "--method", "cilqg,cilqr"], "--method: one method expected"),
    ("plan-plot-not-png", ["plan", "two-static", "--plot", "plan.txt"], "--plot plan.txt: the picture is a PNG"),
    ("plan-plot-empty", ["plan", "two-static", "--plot", ""], "--plot: an empty file name"),
    ("replay-screenshot-empty", ["replay", "OUT", "--screenshot", ""], "--screenshot: an empty file name"),
    ("replay-screenshot-not-png", ["replay", "OUT", "--screenshot", "shot.jpg"],
     "--screenshot shot.jpg: the picture is a PNG image, so its name must end in .png"),
    ("replay-screenshot-under-a-file", ["replay", "OUT", "--screenshot", "FILE/shot.png"],
     "exists and is not a folder"),
    ("replay-print-and-screenshot", ["replay", "OUT", "--print", "--screenshot", "shot.png"],
     "--print and --screenshot: give one"),
    ("validate-out-empty", VALIDATE + ["--out", ""], "--out: an empty path"),
    ("profile-method-unknown", ["profile", "two-static", "--method", "nope"], "--method: unknown method 'nope'"),
    ("profile-runs-0", ["profile", "two-static", "--runs", "0"], "--runs"),
    ("profile-runs-abc", ["profile", "two-static", "--runs", "abc"], "argument --runs"),
    ("bench-runs-0", ["bench", "--runs", "0"], "--runs"),
    ("bench-runs-negative", ["bench", "--runs", "-5"], "--runs"),
    ("bench-methods-unknown", ["bench", "--methods", "nope"], "--methods: unknown method 'nope'"),
    ("bench-scenarios-unknown", ["bench", "--scenarios", "nope"], "--scenarios: unknown scenario 'nope'"),
    ("bench-scenarios-empty", ["bench", "--scenarios", ","], "--scenarios"),
    ("bench-scenarios-empty-name", ["bench", "--scenarios", "two-static,,dynamic"],
     "--scenarios: an empty scenario name in 'two-static,,dynamic'"),
    ("figures-scenarios-empty-name", ["figures", "--scenarios", "dynamic,", "--out", "OUT"],
     "--scenarios: an empty scenario name in 'dynamic,'"),
    ("record-no-method", ["record", "two-static", "--episode", "0", "--seed", "0"], "required: --method"),
    ("record-method-unknown", RECORD + ["--method", "nope"], "--method: unknown method 'nope'"),
    ("record-episode-negative", RECORD + ["--episode", "-1"], "--episode"),
    ("record-episode-huge", RECORD + ["--episode", "99999999999999999999999"], "--episode must be in [0, 2,000,000)"),
    ("record-episode-abc", RECORD + ["--episode", "abc"], "argument --episode"),
    ("record-seed-negative", RECORD + ["--seed", "-1"], "--seed"),
    ("record-out-under-a-file", RECORD + ["--out", "FILE/rec"], "--out"),
    ("replay-no-folder", ["replay", "OUT"], "no such folder"),
    ("replay-method-unknown", ["replay", "OUT", "--method", "nope"], "--method: unknown method 'nope'"),
    ("replay-episode-abc", ["replay", "OUT", "--episode", "abc"], "argument --episode"),
    ("report-no-folder", ["report", "OUT"], "OUT"),
    ("report-format", ["report", "OUT", "--format", "pdf"], "argument --format: invalid choice: 'pdf'"),
    ("report-timeout-abc", ["report", "OUT", "--screenshot-timeout", "abc"], "argument --screenshot-timeout"),
    ("figures-out-under-a-file", ["figures", "--out", "FILE/figs"], "--out"),
    ("figures-scenarios-unknown", ["figures", "--scenarios", "nope", "--out", "OUT"],
     "--scenarios: unknown scenario 'nope'"),
    ("figures-out-is-a-file", ["figures", "--out", "FILE"], "--out"),
    ("command-unknown", ["nope"], "invalid choice: 'nope'"),
]


# Known failures outside the command line's adapters, each left to the package it belongs to.
OTHER_AREA = {}


@pytest.mark.parametrize("argv, expected", [
    pytest.param(a, e, id=i, marks=[pytest.mark.xfail(strict=True, reason=OTHER_AREA[i])] if i in OTHER_AREA else [])
    for i, a, e in BAD_FLAGS])
def test_bad_flag(argv, expected, empty_cwd, tmp_path, capsys):
    out, existing = tmp_path / "out", tmp_path / "a-file"
    existing.write_text("keep")
    argv = [str(out) if a == "OUT" else a.replace("FILE", str(existing)) for a in argv]
    rc, stdout, lines = run_cli(argv, capsys)
    assert_one_line_error(rc, lines, expected.replace("OUT", str(out)))
    assert stdout == ""
    assert not out.exists(), "nothing may be written for a bad flag"
    assert existing.read_text() == "keep"
    assert list(empty_cwd.iterdir()) == []


# ----------------------------------------------------------------------------- the parser itself
def test_no_command_prints_the_usage(capsys):
    rc, out, lines = run_cli([], capsys)
    assert rc == 2 and out == ""
    assert lines[0].startswith("usage: cilqg ")
    text = "\n".join(lines)
    for name in cli.SUBCOMMANDS:
        assert re.search(rf"^\s+{re.escape(name)}\s", text, re.M), name
    assert "cilqg: error: cilqg" not in text


def test_no_command_from_the_real_entry_point():
    proc = subprocess.run([sys.executable, "-m", "montecarlo.cli"], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2 and proc.stdout == ""
    assert proc.stderr.startswith("usage: cilqg ") and "validate" in proc.stderr


def _options(parser):
    """``(command, option strings, help)`` of every argument of every subcommand."""
    for name, sub in parser.commands.items():
        for action in sub._actions:
            if action.dest != "help":
                yield name, "/".join(action.option_strings) or action.dest, action.help


@pytest.mark.parametrize("command, option, help_text",
                         [pytest.param(*o, id=f"{o[0]} {o[1]}") for o in _options(cli.build_parser())])
def test_every_option_has_help(command, option, help_text):
    assert help_text and help_text.strip() and help_text != "==SUPPRESS==", f"cilqg {command} {option}"


# ----------------------------------------------------------------------------- replay from anywhere
@pytest.fixture(scope="module")
def logged_run(tmp_path_factory):
    """A two-episode CILQR campaign of a short two-static, every episode recorded (``--log all``)."""
    root = tmp_path_factory.mktemp("logged")
    scenario = root / "short.toml"
    text = re.sub(r"(?m)^horizon = 50\b", "horizon = 20", TWO_STATIC)
    scenario.write_text(re.sub(r"(?m)^steps = \d+\b", "steps = 8", text))
    run = root / "run"
    rc = cli.main(["validate", str(scenario), "--methods", "cilqr", "--episodes", "2", "--jobs", "1",
                   "--log", "all", "--out", str(run), "--json"])
    assert rc == 0
    return run


def _paths(stdout):
    found = dict(line.split(": ", 1) for line in stdout.splitlines() if ": " in line)
    return Path(found["rrd"]), Path(found["mcap"])


def test_replay_print_from_another_directory(logged_run, empty_cwd, capsys):
    rc, out, lines = run_cli(["replay", logged_run, "--print"], capsys)
    assert (rc, lines) == (0, [])
    for path, suffix in zip(_paths(out), (".rrd", ".mcap")):
        assert path.is_absolute() and path.is_file() and path.suffix == suffix, path
        assert path.parent == logged_run / "episodes"
    rc, out, _ = run_cli(["replay", logged_run, "--print", "--method", "cilqr", "--episode", "1"], capsys)
    assert rc == 0 and _paths(out)[0] == logged_run / "episodes" / "cilqr-1.rrd"
    assert list(empty_cwd.iterdir()) == []


def test_replay_print_with_a_relative_folder(logged_run, monkeypatch, capsys):
    monkeypatch.chdir(logged_run.parent.parent)
    rc, out, _ = run_cli(["replay", Path(logged_run.parent.name) / logged_run.name, "--print"], capsys)
    assert rc == 0
    monkeypatch.chdir("/")
    assert all(p.is_absolute() and p.is_file() for p in _paths(out))


@pytest.mark.viewer
def test_replay_screenshot_from_another_directory(logged_run, empty_cwd, capsys):
    if not vulkan_icd_files():
        pytest.skip("no Vulkan driver (ICD manifest) for the headless Rerun viewer: "
                    "apt-get install mesa-vulkan-drivers")
    rc, out, lines = run_cli(["replay", logged_run, "--screenshot", "shot.png"], capsys)
    assert (rc, lines) == (0, []), out
    png = empty_cwd / "shot.png"
    assert png.is_file() and png.stat().st_size > 0
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert str(png) in out
    assert sorted(p.name for p in empty_cwd.iterdir()) == ["shot.png"]  # no part file left


@pytest.mark.parametrize("timeout", ["0", "-1", "nan"])
def test_report_rejects_an_impossible_screenshot_timeout(timeout, logged_run, tmp_path, capsys):
    run = tmp_path / "run"
    shutil.copytree(logged_run, run)
    rc, _, lines = run_cli(["report", run, "--screenshot-timeout", timeout], capsys)
    assert_one_line_error(rc, lines, "--screenshot-timeout")
    assert sorted(p.name for p in run.iterdir()) == sorted(p.name for p in logged_run.iterdir())


def test_a_report_picture_says_which_step_it_shows(logged_run, tmp_path, monkeypatch):
    """The report pictures each worst episode at its worst step (replay --screenshot: at its first
    violation); its caption says which step and constraint, with the margin the table gives."""
    from montecarlo.reporting import report as report_mod
    run = tmp_path / "run"
    shutil.copytree(logged_run, run)
    taken = []

    def fake_screenshot(rrd, out, timeout, step, constraint):   # the picture itself is the viewer's tests' part
        taken.append((Path(rrd).name, step, constraint))
        Path(out).write_bytes(b"\x89PNG\r\n\x1a\n")

    monkeypatch.setattr(report_mod, "screenshot", fake_screenshot)
    text = report_mod.write_report(run, fmt="md").read_text(encoding="utf-8")
    text = text[text.index("## 8. Worst episodes"):]
    assert taken
    for rrd, step, constraint in taken:
        idx = int(rrd.split("-")[1].split(".")[0])
        row = next(line for line in text.splitlines() if line.startswith(f"| `cilqr` | {idx} |"))
        margin, k, name = (c.strip() for c in row.strip("|").split("|")[2:5])
        assert (int(k), name) == (step, constraint)
        assert (f"CILQR episode {idx}: the Rerun viewer's picture of its recording at its worst step "
                f"(step k = {step}, {constraint}: margin {margin} m)") in text


def test_replay_viewer_that_cannot_start_is_an_error(logged_run, empty_cwd, monkeypatch, capsys):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    rc, out, lines = run_cli(["replay", logged_run], capsys)
    assert_one_line_error(rc, lines, "cannot start the Rerun viewer")
    assert str(logged_run / "episodes") in lines[0] and out == ""


# ----------------------------------------------------------------------------- record's folder
def test_record_into_a_campaign_folder_is_refused(logged_run, tmp_path, capsys):
    """``record --out`` naming a campaign's folder would replace recordings its store points to
    (with an episode of another seed or scenario): one line naming --out, nothing touched."""
    run = tmp_path / "run"
    shutil.copytree(logged_run, run)
    before = {p.name: p.read_bytes() for p in (run / "episodes").iterdir()}
    rc, out, lines = run_cli(["record", "two-static", "--method", "cilqr", "--episode", "1", "--seed", "7",
                              "--out", run], capsys)
    assert_one_line_error(rc, lines, f"--out {run}: holds a campaign store (campaign.sqlite)")
    assert "a record folder is separate from a campaign's" in lines[0] and out == ""
    assert {p.name: p.read_bytes() for p in (run / "episodes").iterdir()} == before
    assert sorted(p.name for p in run.iterdir()) == sorted(p.name for p in logged_run.iterdir())


def test_record_default_folder_is_a_safe_name_inside_logs(empty_cwd, tmp_path, capsys):
    """A scenario named ``../evil name`` records into ``logs/record-evil_name`` (the name cleaned as
    validate's run folder's is), not beside ``logs/``."""
    text = re.sub(r"(?m)^horizon = 50\b", "horizon = 20", TWO_STATIC)
    text = re.sub(r"(?m)^steps = \d+\b", "steps = 4", text)
    scenario = tmp_path / "evil.toml"
    scenario.write_text(mutate('name = "two-static"', 'name = "../evil name"', text))
    rc, out, lines = run_cli(["record", scenario, "--method", "cilqr", "--episode", "0", "--seed", "0"], capsys)
    assert (rc, lines) == (0, []), out
    assert sorted(str(p.relative_to(empty_cwd)) for p in empty_cwd.rglob("*")) == [
        "logs", "logs/record-evil_name", "logs/record-evil_name/episodes",
        "logs/record-evil_name/episodes/cilqr-0.mcap", "logs/record-evil_name/episodes/cilqr-0.rrd"]
