"""Recordings that cannot be written: a full disk, an unwritable folder; never a .part left, one plain line."""
import errno
import re
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from montecarlo import cli
from montecarlo.recording import base
from montecarlo.recording.recorders import record_episode
from montecarlo.results.store import Store
from montecarlo.runs.campaign import run_campaign
from synthetic import SEED, episode, make_episode, make_scenario, scenario  # noqa: F401  (fixtures)

pytestmark = pytest.mark.slow  # records and runs campaigns

ANSI = re.compile(r"\x1b\[[0-9;]*m")


def leftovers(folder):
    return sorted(p.name for p in Path(folder).rglob("*") if p.is_file())


@pytest.mark.parametrize("fmt", ["mcap", "rrd"])
def test_disk_full_mid_write_removes_the_part(tmp_path, scenario, episode, monkeypatch, fmt):
    """The device fills up while the recording is written: ENOSPC naming the file, no .part left."""
    real_open = open

    class FillsUp:
        def __init__(self, path, mode):
            self.fh = real_open(path, mode)

        def write(self, data):
            self.fh.write(bytes(data[:1000]))   # some of it reaches the disk, then the device is full
            raise OSError(errno.ENOSPC, "No space left on device")

        def __enter__(self):
            return self

        def __exit__(self, *exc):
            self.fh.close()

    monkeypatch.setattr(base, "open", FillsUp, raising=False)
    with pytest.raises(OSError) as err:
        record_episode(tmp_path, scenario, episode, formats=(fmt,), seed_info=SEED)
    assert err.value.errno == errno.ENOSPC
    msg = f"{type(err.value).__name__}: {err.value}"
    assert "\n" not in msg and "No space left on device" in msg and f"cilqg-3.{fmt}.part" in msg
    assert leftovers(tmp_path) == []


def nearly_full(monkeypatch):
    """The device of every recording has just more than the reserve free."""
    real = base.shutil.disk_usage

    def usage(path):
        u = real(path)
        return type(u)(u.total, u.total - base.FREE_SPACE_RESERVE, base.FREE_SPACE_RESERVE + 10_000)

    monkeypatch.setattr(base.shutil, "disk_usage", usage)


def test_low_free_space_refuses_the_recording(tmp_path, scenario, episode, monkeypatch):
    """A recording that would leave less than the reserve free is not written (the store needs the space)."""
    nearly_full(monkeypatch)
    for fmt in ("mcap", "rrd"):
        with pytest.raises(OSError) as err:
            record_episode(tmp_path, scenario, episode, formats=(fmt,), seed_info=SEED)
        assert err.value.errno == errno.ENOSPC and "\n" not in str(err.value)
    assert leftovers(tmp_path) == []


def test_write_error_is_one_plain_line_and_leaves_nothing(tmp_path):
    """A real write failure of the operating system (a file-size limit: EFBIG past 50 kB) in a
    fresh process: both formats fail with one plain line each, the SDK prints nothing, no .part."""
    out = tmp_path / "run"
    code = textwrap.dedent(f"""
        import resource, signal, sys
        sys.path.insert(0, {str(Path(__file__).parent)!r})
        from test_recorders import SEED, make_episode, make_scenario
        from montecarlo.recording.recorders import record_episode
        sc = make_scenario()
        ep = make_episode(sc)
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)   # a write past the limit fails with EFBIG
        resource.setrlimit(resource.RLIMIT_FSIZE, (50_000, resource.RLIM_INFINITY))
        for fmt in ("mcap", "rrd"):
            try:
                record_episode({str(out)!r}, sc, ep, formats=(fmt,), seed_info=SEED)
                print(fmt, "written")
            except Exception as exc:
                print(fmt, f"failed: {{type(exc).__name__}}: {{exc}}")
    """)
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    lines = proc.stdout.splitlines()
    assert len(lines) == 2, proc.stdout
    for fmt, line in zip(("mcap", "rrd"), lines):
        assert line.startswith(f"{fmt} failed: OSError: [Errno {errno.EFBIG}]") and f"cilqg-3.{fmt}.part" in line
    assert not ANSI.search(proc.stderr) and "WARN" not in proc.stderr and "ERROR" not in proc.stderr, proc.stderr
    assert leftovers(out) == []


def test_campaign_on_a_nearly_full_disk_completes_with_one_warning_per_recording(small_scenario, tmp_path,
                                                                                 monkeypatch, capsys):
    """``--log all`` on a nearly full disk: every episode is stored, each failed recording is one
    plain warning line, and no recording file or .part is left."""
    nearly_full(monkeypatch)
    out = tmp_path / "run"
    run_campaign(small_scenario, "cilqg", 3, 1, 0, out, log="all", progress=True)
    warnings = [l for l in capsys.readouterr().err.splitlines() if l.startswith("warning:")]
    assert len(warnings) == 3 * 2, warnings
    for w in warnings:
        assert "recording failed: OSError: [Errno 28] No space left on device" in w and not ANSI.search(w)
    with Store(out) as store:
        rows = store.episode_rows("cilqg")
    assert sorted(r["idx"] for r in rows) == [0, 1, 2] and not any(r["rrd"] or r["mcap"] for r in rows)
    assert leftovers(out / "episodes") == []


def test_record_to_an_unwritable_out_is_one_line_and_exit_2(tmp_path, capsys):
    """``cilqg record --out`` where nothing can be written: one line naming --out, exit 2, checked
    before the episode runs."""
    blocker = tmp_path / "a-file"
    blocker.write_text("x")
    rc = cli.main(["record", "two-static", "--method", "cilqg", "--episode", "0", "--seed", "0",
                   "--out", str(blocker / "sub")])
    captured = capsys.readouterr()
    assert rc == 2
    assert captured.err.count("\n") == 1 and "--out" in captured.err and "is not a folder" in captured.err
    assert "steps" not in captured.out, "the episode should not have run"
    assert blocker.read_text() == "x" and leftovers(tmp_path) == ["a-file"]


def test_an_rrd_interrupted_while_written_leaves_nothing_and_the_sdk_says_nothing(tmp_path):
    """Ctrl-C while an episode's ``.rrd`` is built in memory (as in a campaign stopped mid-recording):
    no ``.part`` is left, and the SDK does not log "Dropping data in BinaryStreamStorage" (a WARN
    line with colour codes) when the abandoned in-memory stream is freed."""
    out = tmp_path / "run"
    code = textwrap.dedent(f"""
        import sys
        sys.path.insert(0, {str(Path(__file__).parent)!r})
        from synthetic import SEED, make_episode, make_scenario
        from montecarlo.recording import rerun_recorder
        from montecarlo.recording.recorders import record_episode
        real = rerun_recorder.RerunRecorder._send_margins

        def interrupted(self, steps):   # half the episode is in the stream when Ctrl-C arrives
            real(self, steps)
            raise KeyboardInterrupt
        rerun_recorder.RerunRecorder._send_margins = interrupted
        sc = make_scenario()
        try:
            record_episode({str(out)!r}, sc, make_episode(sc), formats=("rrd",), seed_info=SEED)
        except KeyboardInterrupt:
            print("interrupted", flush=True)
        import gc
        gc.collect()
    """)
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0 and proc.stdout == "interrupted\n", proc.stderr
    assert proc.stderr == "", proc.stderr
    assert leftovers(tmp_path) == []


def test_ctrl_c_while_the_sdk_frees_a_stream_is_not_lost(tmp_path):
    """Ctrl-C arriving while the Rerun SDK's finalizer (``RecordingStream.__del__``, run when a
    recorder lets its stream go) runs Python code: raised there, it was "ignored" (a traceback on
    stderr) and lost, and an interrupted campaign went on to its end.  It is now raised once the
    recording returns."""
    out = tmp_path / "run"
    code = textwrap.dedent(f"""
        import signal, sys
        sys.path.insert(0, {str(Path(__file__).parent)!r})
        import rerun
        from cilqg.interrupts import handling
        from synthetic import SEED, make_episode, make_scenario
        from montecarlo.recording.recorders import record_episode
        real_del = rerun.RecordingStream.__del__
        sent = []

        def finalizer(self):        # Ctrl-C arrives while the SDK frees the episode's stream
            if not sent:
                sent.append(1)
                signal.raise_signal(signal.SIGINT)
            real_del(self)
        rerun.RecordingStream.__del__ = finalizer
        sc = make_scenario()
        signal.signal(signal.SIGINT, signal.default_int_handler)   # even when started with SIGINT ignored
        with handling(signal.SIGINT):   # as the command line runs
            try:
                record_episode({str(out)!r}, sc, make_episode(sc), formats=("rrd",), seed_info=SEED)
                print("recorded, the interrupt lost")
            except KeyboardInterrupt:
                print("interrupted")
    """)
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0 and proc.stdout == "interrupted\n", (proc.stdout, proc.stderr)
    assert proc.stderr == "", proc.stderr
