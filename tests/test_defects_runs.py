"""`cilqg validate` as a new user meets it: failed episodes, killed parents, hostile names and paths,
read-only stores, impossible sizes, lost Dask workers, the progress bar and where the run lives."""
import contextlib
import dataclasses
import io
import json
import os
import shutil
import signal
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import pytest

from cilqg import interrupts
from montecarlo import cli
from montecarlo.cli import validate as cli_validate
from montecarlo.errors import CampaignAborted
from montecarlo.loop import simulator
from montecarlo.results.store import Store, store_path
from montecarlo.runs import campaign as campaign_mod
from montecarlo.runs.campaign import run_campaign

pytestmark = pytest.mark.slow  # runs and kills campaigns

TIMING = {"solve_ms", "elapsed_s"}
KILL_EPISODES = 200  # gbsp episodes of the killed runs: enough that a kill lands mid-run


@pytest.fixture(scope="module")
def finished_run(scenario_file, tmp_path_factory):
    """A finished run of 3 gbsp episodes (copied by the tests that need a store)."""
    out = tmp_path_factory.mktemp("finished") / "run"
    run_campaign(scenario_file, "gbsp", 3, 1, 0, out, progress=False)
    return out


def rows(run_dir):
    """(episode rows, step rows) without the wall-clock columns."""
    with Store(run_dir, readonly=True) as st:
        eps = [{k: v for k, v in r.items() if k not in TIMING} for r in st.episode_rows()]
        steps = [{k: v for k, v in r.items() if k not in TIMING} for r in st.step_rows()]
    return eps, steps


def one_line_error(capsys, needle):
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and needle in err, err
    return err


# ------------------------------------------------------------------ 1. every episode fails
def _fail_sensing(monkeypatch, methods):
    """Every episode of ``methods`` raises in the sensor model at its first step."""
    real_sense = simulator.sense
    running = {}  # the method of the episode running (the worker runs in this process with --jobs 1)

    def sense(scenario, world, streams):
        if running.get("method") in methods:
            raise RuntimeError("injected sensor failure")
        return real_sense(scenario, world, streams)

    from montecarlo.runs import worker
    real_episode = worker.run_episode

    def run_episode(scenario, method, *args, **kw):
        running["method"] = method
        return real_episode(scenario, method, *args, **kw)

    monkeypatch.setattr(simulator, "sense", sense)
    monkeypatch.setattr(worker, "run_episode", run_episode)


def test_all_episodes_failed_gives_no_verdict_and_exit_1(scenario_file, tmp_path, monkeypatch, capsys):
    _fail_sensing(monkeypatch, {"cilqr", "gbsp"})
    out = tmp_path / "run"
    rc = cli.main(["validate", scenario_file, "--methods", "cilqr,gbsp", "--episodes", "3", "--jobs", "1",
                   "--out", str(out), "--json"])
    captured = capsys.readouterr()
    assert rc == 1
    res = json.loads(captured.out)
    assert res["failed_episodes"] == 6
    for m in ("cilqr", "gbsp"):
        s = res["methods"][m]
        assert s["episodes"] == 0 and s["failed_episodes"] == 3
        assert s["verdict"] is None and s["verdict_detail"]["verdict"] is None
        assert s["first_error"] == "RuntimeError: injected sensor failure"
        assert "all 3 episodes failed: RuntimeError: injected sensor failure" == s["no_verdict"]
    err_lines = [ln for ln in captured.err.splitlines() if ln.startswith("cilqg: error:")]
    assert len(err_lines) == 1 and "no episode could be measured" in err_lines[0]
    assert "RuntimeError: injected sensor failure" in err_lines[0]

    rc = cli.main(["validate", scenario_file, "--resume", "--out", str(out)])  # the table of the same store
    table = capsys.readouterr().out
    assert rc == 1
    verdict_row = next(ln for ln in table.splitlines() if ln.startswith("verdict"))
    assert verdict_row.split()[1:] == ["no", "verdict", "no", "verdict"] and "inconclusive" not in table
    failed_row = next(ln for ln in table.splitlines() if ln.startswith("failed"))
    assert failed_row.split()[1:] == ["all", "3", "all", "3"]
    assert "cilqr: 3 of 3 episodes FAILED (no verdict); first error: RuntimeError: injected sensor failure" in table


def test_one_method_failing_has_no_verdict_the_other_has_one(scenario_file, tmp_path, monkeypatch, capsys):
    _fail_sensing(monkeypatch, {"cilqr"})
    rc = cli.main(["validate", scenario_file, "--methods", "cilqr,gbsp", "--episodes", "2", "--jobs", "1",
                   "--out", str(tmp_path / "run"), "--json"])
    res = json.loads(capsys.readouterr().out)
    assert rc == 0  # something was measured
    assert res["methods"]["cilqr"]["verdict"] is None and res["methods"]["cilqr"]["failed_episodes"] == 2
    assert res["methods"]["gbsp"]["verdict"] in ("holds", "violated", "inconclusive")
    assert res["methods"]["gbsp"]["first_error"] is None and res["failed_episodes"] == 2


# ------------------------------------------------------------------ 2. a killed parent leaves no process behind
def _group_members(pgid):
    """Live (not zombie) processes of process group ``pgid``, read from /proc."""
    out = []
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            stat = Path(f"/proc/{entry}/stat").read_text()
        except OSError:
            continue
        fields = stat[stat.rindex(")") + 2:].split()  # state ppid pgrp ...
        if fields[0] != "Z" and int(fields[2]) == pgid:
            out.append(int(entry))
    return out


def _describe(pids):
    """Each pid with its parent and command line, for a failure message."""
    out = []
    for pid in pids:
        with contextlib.suppress(OSError):
            stat = Path(f"/proc/{pid}/stat").read_text()
            cmd = Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
            out.append(f"{pid} (ppid {stat[stat.rindex(')') + 2:].split()[1]}): {cmd[:200]}")
    return "; ".join(out)


def _stored(out, method="gbsp"):
    """Episodes of ``method`` in the store of ``out`` (0 while it is being created)."""
    if not store_path(out).is_file():
        return 0
    try:
        with Store(out, readonly=True) as st:
            return len(st.finished(method))
    except sqlite3.Error:
        return 0


@pytest.fixture(scope="module")
def kill_reference(scenario_file, tmp_path_factory):
    """The uninterrupted in-process run the killed-and-resumed ones must equal."""
    out = tmp_path_factory.mktemp("kill-ref") / "run"
    run_campaign(scenario_file, "gbsp", KILL_EPISODES, 1, 0, out, progress=False)
    return out


def _watching_child(parent_pid_expr):
    """Python source of a process that calls `watch_parent` then lingers for 60 s (exit 0)."""
    return ("import os, time\n"
            "from montecarlo.runs.worker import watch_parent\n"
            f"watch_parent({parent_pid_expr}, interval=0.05)\n"
            "print('watching', flush=True)\n"
            "time.sleep(60)\n")


def test_a_worker_whose_parent_died_before_its_initializer_exits_at_once():
    # the parent was killed while the worker was still importing: its ppid is no longer the pid it was given
    from montecarlo.runs.worker import ORPHAN_EXIT_STATUS
    gone = subprocess.Popen([sys.executable, "-c", "pass"])
    gone.wait()
    child = subprocess.run([sys.executable, "-c", _watching_child(gone.pid)], capture_output=True, text=True,
                           timeout=120)
    assert child.returncode == ORPHAN_EXIT_STATUS and "watching" not in child.stdout, child.stderr


def test_a_worker_exits_when_its_parent_is_killed():
    middle = ("import subprocess, sys\n"
              f"child = subprocess.Popen([sys.executable, '-c', {_watching_child('os.getppid()')!r}],"
              " stdout=sys.stdout)\n"
              "print(child.pid, flush=True)\n"
              "child.wait()\n")
    proc = subprocess.Popen([sys.executable, "-c", middle], stdout=subprocess.PIPE, text=True)
    grandchild = int(proc.stdout.readline())
    assert proc.stdout.readline().strip() == "watching"
    assert Path(f"/proc/{grandchild}").exists()
    proc.kill()
    proc.wait()
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline and Path(f"/proc/{grandchild}").exists() \
            and Path(f"/proc/{grandchild}/stat").read_text().split(") ")[1][0] != "Z":
        time.sleep(0.05)
    alive = Path(f"/proc/{grandchild}/stat").exists() and \
        Path(f"/proc/{grandchild}/stat").read_text().split(") ")[1][0] != "Z"
    if alive:
        os.kill(grandchild, signal.SIGKILL)
    assert not alive, "the orphaned worker lived on"


def _sigint_default():
    """Start the run with SIGINT's default action, as from an interactive shell: a shell's
    background job (a test suite started with ``&``) ignores SIGINT, a child inherits that, and
    Python then leaves Ctrl-C ignored."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="reads processes from /proc")
@pytest.mark.parametrize("sig", [signal.SIGKILL, signal.SIGTERM, signal.SIGINT], ids=lambda s: s.name)
def test_killed_parent_leaves_no_process_and_resume_completes(scenario_file, kill_reference, tmp_path, sig):
    out = tmp_path / "run"
    err_file = tmp_path / "stderr.txt"
    cmd = [sys.executable, "-m", "montecarlo.cli", "validate", scenario_file, "--methods", "gbsp",
           "--episodes", str(KILL_EPISODES), "--jobs", "2", "--out", str(out)]
    with open(err_file, "w") as err, open(tmp_path / "stdout.txt", "w") as stdout:
        proc = subprocess.Popen(cmd, stdout=stdout, stderr=err, stdin=subprocess.DEVNULL, start_new_session=True,
                                env={**os.environ, "PYTHONUNBUFFERED": "1"}, preexec_fn=_sigint_default)
    pgid = proc.pid
    try:
        deadline = time.monotonic() + 900  # a cold numba cache compiles first
        while _stored(out) == 0 and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.02)
        assert proc.poll() is None, f"the run ended before the signal: {err_file.read_text()}"
        workers = [p for p in _group_members(pgid) if p != proc.pid]
        assert len(workers) >= 2  # the pool is running (workers + resource trackers)
        os.kill(proc.pid, sig)
        rc = proc.wait(timeout=120)
        deadline = time.monotonic() + 15
        while _group_members(pgid) and time.monotonic() < deadline:
            time.sleep(0.2)
        survivors = _group_members(pgid)
        assert survivors == [], f"processes of the killed run survived: {_describe(survivors)}"
    finally:
        proc.kill()
        proc.wait()
        for pid in _group_members(pgid):  # never leak what this test started
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)

    stderr = err_file.read_text()
    if sig == signal.SIGKILL:
        assert rc == -signal.SIGKILL
    else:
        assert rc == {signal.SIGTERM: 143, signal.SIGINT: 130}[sig]
        hint = stderr.strip().splitlines()[-1]
        assert "campaign interrupted;" in hint and "resume with: cilqg validate" in hint
        assert f"--resume --out {out}" in hint and "--jobs 2" in hint
    stored = _stored(out)
    assert 0 < stored < KILL_EPISODES

    res = run_campaign(scenario_file, out=out, resume=True, jobs=2, progress=False)
    assert res["episodes_run"] == KILL_EPISODES - stored
    assert rows(out) == rows(kill_reference)


def test_a_signal_during_a_critical_call_is_handled_when_it_returns():
    """`cilqg.interrupts`: inside a critical call a handled signal is only recorded, and its handler
    runs (once, however many arrived) when the outermost call returns or raises; outside, at once."""
    events = []

    @interrupts.critical
    def work(inner=False):
        signal.raise_signal(signal.SIGUSR1)
        signal.raise_signal(signal.SIGUSR1)
        if inner:
            work()  # a nested critical call does not deliver it
        events.append("work done")
        return 7

    previous = signal.getsignal(signal.SIGUSR1)
    with interrupts.handling(signal.SIGUSR1, lambda signum, frame: events.append(f"handled {signum}")):
        assert work() == 7
        assert events == ["work done", f"handled {signal.SIGUSR1}"]
        assert work(inner=True) == 7
        assert events[2:] == ["work done", "work done", f"handled {signal.SIGUSR1}"]
        signal.raise_signal(signal.SIGUSR1)
        assert events[-1] == f"handled {signal.SIGUSR1}" and len(events) == 6
    assert signal.getsignal(signal.SIGUSR1) is previous

    def stop(signum, frame):
        raise KeyboardInterrupt
    with interrupts.handling(signal.SIGUSR1, stop):
        with pytest.raises(KeyboardInterrupt):
            work()
    assert events[-1] == "work done"  # the call finished before the handler raised


def test_an_in_process_campaign_stops_cleanly_in_the_middle_of_its_solves(tmp_path):
    """``--jobs 1`` solves in the main process.  A signal arriving while numba's dispatcher typed a
    kernel's arguments raised there and crashed the process (segmentation fault, exit 139, no
    resume command) in 4 of 6 interrupts.  Now it is handled when the solve returns
    (`cilqg.interrupts`): two SIGINTs and two SIGTERMs, each where it happens to fall."""
    for attempt, sig in enumerate([signal.SIGINT, signal.SIGTERM] * 2):
        out = tmp_path / f"run{attempt}"
        cmd = [sys.executable, "-m", "montecarlo.cli", "validate", "two-static", "--methods", "cilqg",
               "--episodes", "10000", "--jobs", "1", "--out", str(out)]  # the built-in's solves: 4 of 6 crashed
        proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, stdin=subprocess.DEVNULL,
                                text=True, preexec_fn=_sigint_default)
        try:
            deadline = time.monotonic() + 900  # a cold numba cache compiles first
            while _stored(out, "cilqg") < 2 and proc.poll() is None and time.monotonic() < deadline:
                time.sleep(0.01)
            assert proc.poll() is None, "the run ended before the signal"
            os.kill(proc.pid, sig)
            _, stderr = proc.communicate(timeout=120)
        finally:
            proc.kill()
            proc.wait()
        assert proc.returncode == {signal.SIGTERM: 143, signal.SIGINT: 130}[sig], (sig.name, stderr[-2000:])
        assert "campaign interrupted;" in stderr and f"--resume --out {out} --jobs 1" in stderr


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="reads processes from /proc")
@pytest.mark.parametrize("backend", ["loky", "dask"])
def test_a_ctrl_c_to_the_process_group_stops_the_workers_quietly(tmp_path, backend):
    """A terminal's Ctrl-C reaches every process of the group, the workers too.  Each loky worker
    crashed (``Fatal Python error: Segmentation fault``, a KeyboardInterrupt raised inside numba's
    dispatch, and a page of stacks), and each Dask worker printed a KeyboardInterrupt traceback:
    only the campaign's process handles it now, and stderr holds its two lines."""
    for attempt in range(2 if backend == "loky" else 1):
        out = tmp_path / f"run{attempt}"
        cmd = [sys.executable, "-m", "montecarlo.cli", "validate", "two-static", "--methods", "cilqg",
               "--episodes", "5000", "--jobs", "2", "--backend", backend, "--out", str(out)]
        proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, stdin=subprocess.DEVNULL,
                                text=True, start_new_session=True, preexec_fn=_sigint_default)
        try:
            deadline = time.monotonic() + 900  # a cold numba cache compiles first
            while _stored(out, "cilqg") < 2 and proc.poll() is None and time.monotonic() < deadline:
                time.sleep(0.01)
            assert proc.poll() is None, "the run ended before the signal"
            os.killpg(proc.pid, signal.SIGINT)
            _, stderr = proc.communicate(timeout=120)
        finally:
            proc.kill()
            proc.wait()
            for pid in _group_members(proc.pid):
                with contextlib.suppress(ProcessLookupError):
                    os.kill(pid, signal.SIGKILL)
        lines = stderr.strip().splitlines()
        assert proc.returncode == 130, stderr[-3000:]
        assert len(lines) == 2 and lines[0].startswith("validate two-static:"), stderr[-3000:]
        assert lines[1].startswith("campaign interrupted;") and f"--resume --out {out}" in lines[1]


# ------------------------------------------------------------------ 3. the default run directory stays in logs/
@pytest.mark.parametrize("name, expected", [
    ("../../x", "x"), ("/etc/cron.d", "etc_cron.d"), ("a\0b", "a_b"), ("..", "scenario"), (".", "scenario"),
    ("", "scenario"), ("two static/ü", "two_static_"), ("-rf", "rf"), ("ok-name_1.2", "ok-name_1.2"),
])
def test_safe_component(name, expected):
    from montecarlo.runs.rundir import safe_component
    assert safe_component(name) == expected


@pytest.mark.parametrize("name", ["../../x", "/tmp/abs-name", "a\0b", "..", "x" * 300])
def test_default_run_dir_stays_in_logs(tmp_path, name):
    from montecarlo.runs.rundir import default_run_dir
    logs = tmp_path / "logs"
    out = default_run_dir(name, root=logs)
    assert out.parent == logs and out.is_absolute() and len(out.name) < 130


def test_hostile_scenario_name_runs_inside_logs(scenario_file, tmp_path, monkeypatch):
    real_load = campaign_mod.load
    monkeypatch.setattr(campaign_mod, "load", lambda arg: dataclasses.replace(real_load(arg), name="../../escape"))
    work = tmp_path / "a" / "b"
    work.mkdir(parents=True)
    monkeypatch.chdir(work)
    res = run_campaign(scenario_file, "gbsp", 1, 1, 0, progress=False)
    run_dir = Path(res["run_dir"])
    assert run_dir.parent == work / "logs" and run_dir.name.startswith("escape-")
    assert sorted(p.name for p in tmp_path.rglob("*") if p.is_dir() and "logs" not in p.parts) == ["a", "b"]


# ------------------------------------------------------------------ 4./5. unwritable targets, read-only stores
@contextlib.contextmanager
def read_only(folder):
    """``folder`` made read-only by a read-only bind mount over itself (root can write through
    chmod).  Skips if mounting is not allowed."""
    if os.geteuid() != 0 or not shutil.which("mount"):
        pytest.skip("a read-only bind mount needs root")
    folder = str(folder)
    ok = subprocess.run(["mount", "--bind", folder, folder], capture_output=True).returncode == 0
    if ok and subprocess.run(["mount", "-o", "remount,ro,bind", folder], capture_output=True).returncode != 0:
        subprocess.run(["umount", folder], capture_output=True)
        ok = False
    if not ok:
        pytest.skip("mount --bind is not allowed here")
    try:
        yield Path(folder)
    finally:
        if os.getcwd().startswith(folder):  # a busy mount point cannot be unmounted
            os.chdir(os.path.dirname(folder))
        subprocess.run(["umount", folder], check=True)


def test_out_below_a_file_exits_2(scenario_file, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "file").write_text("x")
    assert cli.main(["validate", scenario_file, "--episodes", "1", "--out", str(tmp_path / "file" / "run")]) == 2
    one_line_error(capsys, "--out")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["file"]
    if Path("/proc/self").is_dir():  # passes the access checks (root), yet no folder can be made there
        assert cli.main(["validate", scenario_file, "--episodes", "1", "--out", "/proc/cilqg-test/run"]) == 2
        one_line_error(capsys, "--out")


def test_store_file_that_is_a_directory_exits_2(scenario_file, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "run" / "campaign.sqlite").mkdir(parents=True)
    assert cli.main(["validate", scenario_file, "--episodes", "1", "--out", str(tmp_path / "run")]) == 2
    one_line_error(capsys, "campaign.sqlite")
    assert cli.main(["validate", scenario_file, "--resume", "--out", str(tmp_path / "run")]) == 2
    one_line_error(capsys, "campaign.sqlite")
    assert [p.name for p in (tmp_path / "run").iterdir()] == ["campaign.sqlite"]
    assert list((tmp_path / "run" / "campaign.sqlite").iterdir()) == []


def test_read_only_out_exits_2(scenario_file, tmp_path, monkeypatch, capsys):
    ro = tmp_path / "ro"
    ro.mkdir()
    monkeypatch.chdir(tmp_path)
    with read_only(ro):
        assert cli.main(["validate", scenario_file, "--episodes", "1", "--out", str(ro / "run")]) == 2
        one_line_error(capsys, "read-only file system")
        monkeypatch.chdir(ro)  # the default logs/ folder in a read-only working directory
        assert cli.main(["validate", scenario_file, "--episodes", "1"]) == 2
        one_line_error(capsys, "--out")
        assert list(ro.iterdir()) == []


def test_resume_of_a_read_only_store_exits_2_and_reads_work(finished_run, scenario_file, tmp_path, capsys):
    ro = tmp_path / "ro"
    shutil.copytree(finished_run, ro)
    before = rows(ro)
    files = sorted(p.name for p in ro.iterdir())
    with read_only(ro):
        assert cli.main(["validate", scenario_file, "--resume", "--out", str(ro), "--episodes", "5"]) == 2
        one_line_error(capsys, "read-only")
        assert cli_validate._failure_lines(str(store_path(ro))) == []  # read-only readers still work
        assert rows(ro) == before
        with Store(ro, readonly=True) as st:
            assert st.count() == 3 and st.failures() == []
        assert sorted(p.name for p in ro.iterdir()) == files  # no -wal/-shm left behind


def test_readers_leave_a_finished_run_as_they_found_it(finished_run, tmp_path, capsys):
    """compare, report and a read-only `Store` leave no ``-wal``/``-shm`` file beside the store of a
    finished campaign (a ``mode=ro`` connection may not delete the ones it creates)."""
    run = tmp_path / "run"
    shutil.copytree(finished_run, run)
    assert sorted(p.name for p in run.iterdir()) == ["campaign.sqlite"]
    before = rows(run)
    assert cli.main(["compare", str(run)]) == 0
    assert cli.main(["report", str(run), "--no-screenshots"]) == 0
    capsys.readouterr()
    with Store(run, readonly=True) as st:
        assert st.count() == 3
        with pytest.raises(sqlite3.OperationalError, match="readonly"):   # a reader cannot write
            st._db.execute("DELETE FROM episodes")
    assert not [p.name for p in run.iterdir() if p.name.startswith("campaign.sqlite-")]
    assert rows(run) == before


def test_read_only_store_left_by_a_killed_campaign_reads_its_wal(finished_run, tmp_path):
    """A killed campaign leaves committed episodes in ``campaign.sqlite-wal``: read-only readers
    on read-only media must see them (not silently read the main file alone)."""
    live = tmp_path / "live"
    shutil.copytree(finished_run, live)
    writer = Store(live)
    writer._db.execute("PRAGMA wal_autocheckpoint=0")  # keep the new rows in the WAL, as a kill would
    writer.delete_episode("gbsp", 2)
    ro, no_shm = tmp_path / "ro", tmp_path / "no-shm"
    shutil.copytree(live, ro)          # the files as the killed writer left them
    shutil.copytree(live, no_shm)
    writer.close()
    assert (ro / "campaign.sqlite-wal").stat().st_size > 0
    (no_shm / "campaign.sqlite-shm").unlink()
    with read_only(ro):
        with Store(ro, readonly=True) as st:
            assert st.finished("gbsp") == {0, 1}  # the deletion in the WAL is seen
    with read_only(no_shm):
        with pytest.raises(sqlite3.OperationalError, match="read-only media"):
            Store(no_shm, readonly=True)


# ------------------------------------------------------------------ 6. bounds, checked before writing
def test_huge_episodes_exit_2_before_writing(scenario_file, tmp_path, monkeypatch, capsys):
    from montecarlo.runs.campaign import MAX_EPISODES
    monkeypatch.chdir(tmp_path)
    assert cli.main(["validate", scenario_file, "--episodes", "1000000000", "--jobs", "1"]) == 2
    err = one_line_error(capsys, "--episodes")
    assert str(MAX_EPISODES) in err
    # below the cap but beyond what the statistics can hold in this (pretended 8 GiB) machine's memory
    monkeypatch.setattr(campaign_mod, "_physical_memory", lambda: 8 * 2**30)
    assert cli.main(["validate", scenario_file, "--episodes", str(MAX_EPISODES), "--jobs", "1"]) == 2
    one_line_error(capsys, "memory")
    assert list(tmp_path.iterdir()) == []


def test_jobs_clamped_to_the_work(scenario_file, tmp_path, monkeypatch, capsys):
    started = []
    real = campaign_mod.iter_loky
    monkeypatch.setattr(campaign_mod, "iter_loky", lambda tasks, jobs: started.append(jobs) or real(tasks, jobs))
    assert cli.main(["validate", scenario_file, "--methods", "gbsp", "--episodes", "2", "--jobs", "16",
                     "--out", str(tmp_path / "run"), "--json"]) == 0
    captured = capsys.readouterr()
    out = json.loads(captured.out)
    assert out["jobs"] == 2 and out["backend"] == "loky" and started == [2]
    assert "--jobs 16 clamped to 2 (2 episodes to run)" in captured.err
    res = run_campaign(scenario_file, "gbsp", 1, 16, 0, tmp_path / "one", progress=False)
    # a single episode runs in this process, and the result says so rather than naming a pool that never started
    assert res["jobs"] == 1 and res["backend"] == "in-process" and started == [2]


# ------------------------------------------------------------------ 7. Dask without workers; the resume hint
def test_dask_lost_all_workers_says_so_and_stops(scenario_file, tmp_path, capsys):
    import logging
    from distributed import LocalCluster
    out = tmp_path / "run"
    with LocalCluster(n_workers=1, threads_per_worker=1, processes=True, host="127.0.0.1", dashboard_address=None,
                      silence_logs=logging.ERROR) as cluster:
        address = cluster.scheduler_address

        def lose_the_workers(method, index, n_done):
            if n_done == 1:
                cluster.scale(0)

        # more episodes than the one worker gets through while it is retired (40 raced to the end on a
        # fresh clone: the retirement takes longer than the rest of a short campaign)
        with pytest.raises(CampaignAborted) as info:
            run_campaign(scenario_file, "gbsp", 1000, None, 0, out, backend="dask", scheduler=address,
                         on_workers_lost="stop:1", progress=False, on_episode=lose_the_workers)
    err = capsys.readouterr().err
    assert f"Dask: lost all workers: the scheduler {address} has none; stopping in 1 s" in err
    msg = str(info.value)
    assert "WorkersLost" in msg
    assert msg.endswith(f"resume with: cilqg validate {scenario_file} --resume --out {out} --backend dask "
                        f"--scheduler {address} --on-workers-lost stop:1")
    assert 0 < len(rows(out)[0]) < 1000


def test_a_result_lost_with_its_worker_stops_the_campaign_instead_of_waiting_forever():
    """A worker that leaves takes the results it holds with it.  Gathered in the campaign's thread, a
    finished batch's result lost that way waited for ever (a CI run hung in the test above); now the
    wait watches the workers and stops as ``--on-workers-lost stop:1`` tells."""
    import logging
    from distributed import LocalCluster, wait
    from montecarlo.runs.backends import DaskBackend, WorkersLost, _gather, _WorkerWatch
    with LocalCluster(n_workers=1, threads_per_worker=1, processes=True, host="127.0.0.1", dashboard_address=None,
                      silence_logs=logging.ERROR) as cluster:
        backend = DaskBackend(cluster.scheduler_address, 1)
        try:
            future = backend.client.submit(sum, [40, 2], pure=False)
            wait(future)
            assert future.status == "finished" and _gather(future, None) == 42   # no wait: no watch
            said = []
            watch = _WorkerWatch(backend, "stop", 1.0, said.append)
            cluster.scale(0)
            deadline = time.monotonic() + 60
            while backend.count_workers() and time.monotonic() < deadline:
                time.sleep(0.05)
            assert backend.count_workers() == 0
            t0 = time.monotonic()
            with pytest.raises(WorkersLost):
                _gather(future, watch)
            assert time.monotonic() - t0 < 30
            assert said and said[0].startswith("Dask: lost all workers")
        finally:
            backend.close()


@pytest.mark.parametrize("flags, needle", [
    (["--on-workers-lost", "wait"], "--on-workers-lost needs --backend dask"),
    (["--backend", "dask", "--on-workers-lost", "later"], "--on-workers-lost"),
    (["--backend", "dask", "--on-workers-lost", "stop:-1"], "--on-workers-lost"),
])
def test_bad_on_workers_lost_exits_2(scenario_file, tmp_path, monkeypatch, capsys, flags, needle):
    monkeypatch.chdir(tmp_path)
    assert cli.main(["validate", scenario_file, "--episodes", "1", *flags]) == 2
    one_line_error(capsys, needle)
    assert list(tmp_path.iterdir()) == []


def test_committed_count_comes_from_the_store(scenario_file, tmp_path, monkeypatch, capsys):
    """A signal landing just after an episode's COMMIT (before the loop counts it) must not make the
    message off by one."""
    real_write = Store.write_episode
    calls = []

    def write_then_interrupt(self, *args, **kw):
        real_write(self, *args, **kw)
        calls.append(1)
        if len(calls) == 3:
            raise KeyboardInterrupt

    monkeypatch.setattr(Store, "write_episode", write_then_interrupt)
    out = tmp_path / "run"
    with pytest.raises(KeyboardInterrupt):
        run_campaign(scenario_file, "gbsp", 6, 1, 0, out, progress=False)
    err = capsys.readouterr().err
    assert "3 episodes of this run committed, 3/6 in the store" in err
    assert len(rows(out)[0]) == 3


# ------------------------------------------------------------------ 8. the progress bar's first ETA
def test_eta_ignores_the_warm_up():
    from montecarlo.runs.progress import Progress
    clock = [1000.0]
    bar = Progress(total=320, done=0, workers=2, enabled=True, file=io.StringIO())
    bar.bar._time = lambda: clock[0]
    bar.bar.start_t = bar.bar.last_print_t = clock[0]
    assert bar.bar.format_dict["rate"] == 0  # shown as "?" until the first wave is in
    clock[0] += 60.0            # the warm-up: compile, start the pool, the workers load the kernels
    bar.update(16)              # worker 1's first batch
    bar.update(16)              # worker 2's first batch: the first wave is in, the clock starts
    assert bar.bar.format_dict["rate"] == 0
    for _ in range(4):          # then 32 episodes a second
        clock[0] += 1.0
        bar.update(16)
        bar.update(16)
    d = bar.bar.format_dict
    assert d["rate"] == pytest.approx(32.0)
    remaining = (d["total"] - d["n"]) / d["rate"]
    assert remaining == pytest.approx((320 - 160) / 32.0)  # 5 s, not the minutes a rate from the start gives
    assert d["elapsed"] == pytest.approx(64.0)              # the elapsed time is still the wall time
    bar.close()


# ------------------------------------------------------------------ 9. where the run lives, from the start
def test_run_dir_is_printed_first_and_absolute(scenario_file, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    seen = []

    def at_first_episode(method, index, n_done):
        if n_done == 1:
            seen.append(capsys.readouterr().err)

    rc_res = run_campaign(scenario_file, "gbsp", 2, 1, 0, "rel/run", progress=False, announce=True,
                          on_episode=at_first_episode)
    assert f"run dir {tmp_path / 'rel' / 'run'}" in seen[0]  # before the first episode was committed
    assert rc_res["run_dir"] == str(tmp_path / "rel" / "run")
    table = cli_validate.format_table(rc_res)
    assert table.splitlines()[-1].startswith(f"run dir: {tmp_path / 'rel' / 'run'}  (")


def test_a_dask_scheduler_without_workers_says_it_has_none(scenario_file, tmp_path, capsys):
    """A scheduler no worker has joined: the campaign said '1 dask worker' and then 'lost all workers'."""
    import logging
    from distributed import LocalCluster
    out = tmp_path / "run"
    with LocalCluster(n_workers=0, processes=True, host="127.0.0.1", dashboard_address=None,
                      silence_logs=logging.ERROR) as cluster:
        address = cluster.scheduler_address
        with pytest.raises(CampaignAborted):
            run_campaign(scenario_file, "gbsp", 2, None, 0, out, backend="dask", scheduler=address,
                         on_workers_lost="stop:1", progress=False, announce=True)
    err = capsys.readouterr().err
    assert ", 0 dask workers; run dir" in err and "1 dask worker" not in err, err
    assert f"Dask: no worker has joined: the scheduler {address} has none; stopping in 1 s" in err
    assert "lost all workers" not in err
