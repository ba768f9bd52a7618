"""Where a run folder's recordings are, and how to make one again from a seed.

The store keeps each recording's path relative to its run folder; everything here resolves it
against that folder and hands out absolute paths, so replay works from any directory.

An episode is reproducible from (scenario, method, index, seed) alone: its noise streams are
spawned from ``SeedSequence(seed)`` by the index (`montecarlo.loop.simulator.episode_streams`).
So an episode found in a ``--log none`` campaign gets its recording by `rerecord` with the
campaign's seed, and the re-recorded episode equals the campaign's rows for it.

A campaign's recording is written before its episode's row is committed, so a campaign that stops
in between (Ctrl-C, a crash, SIGKILL) leaves a recording of an episode its store does not hold (a
complete pair, one format, or a ``.part``); `remove_unstored_recordings` removes every one.
"""
import re
from pathlib import Path

from ..errors import UsageError
from ..loop.episode import run_episode
from ..results.store import STORE_FILENAME, Store, has_store
from ..files import writable_folder
from .recorders import episode_basename, episode_dir, record_episode

__all__ = ["episode_paths", "recorded_episodes", "unstored_recordings", "remove_unstored_recordings", "rerecord"]

# a recording's file in DIR/episodes: complete (<method>-<index>.<fmt>) or in progress (.part, .part.compact)
_RECORDING_FILE = re.compile(r".+-\d+\.(mcap|rrd)(\.part(\.compact)?)?")


def episode_paths(run_dir, method, index):
    """``(rrd_path, mcap_path)`` of episode ``method``/``index`` of a run directory."""
    base = episode_dir(run_dir) / episode_basename(method, index)
    return base.with_name(base.name + ".rrd"), base.with_name(base.name + ".mcap")


def _absolute(run_dir, path):
    return None if not path else str((Path(run_dir) / path).resolve())


def recorded_episodes(run_dir, method=None):
    """``(method, index, violating, rrd, mcap)`` of the recorded episodes of a campaign folder (or a
    ``cilqg record`` folder), violating ones first; paths absolute (None: that format is missing)."""
    run_dir = Path(run_dir)
    rows = []
    if has_store(run_dir):
        with Store(run_dir, readonly=True) as store:
            for r in store.episode_rows(method):
                if r.get("rrd") or r.get("mcap"):
                    rows.append((r["method"], r["idx"], bool(r["any_violation"] or r["any_collision"]),
                                 _absolute(run_dir, r.get("rrd")), _absolute(run_dir, r.get("mcap"))))
    else:
        for rrd in sorted(episode_dir(run_dir).glob("*.rrd")):
            m, _, idx = rrd.stem.rpartition("-")
            if (method is None or m == method) and idx.isdigit():
                mcap = rrd.with_suffix(".mcap")
                rows.append((m, int(idx), False, str(rrd.resolve()), str(mcap.resolve()) if mcap.exists() else None))
    rows.sort(key=lambda r: (not r[2], r[0], r[1]))
    return rows


def unstored_recordings(run_dir):
    """The recording files in ``run_dir/episodes`` (complete or ``.part``) that no episode row of the
    run's store points to, sorted; none without a store (a ``cilqg record`` folder)."""
    run_dir = Path(run_dir)
    folder = episode_dir(run_dir)
    if not has_store(run_dir) or not folder.is_dir():
        return []
    with Store(run_dir, readonly=True) as store:
        stored = {(run_dir / r[fmt]).resolve() for r in store.episode_rows() for fmt in ("rrd", "mcap") if r.get(fmt)}
    return sorted(p for p in folder.iterdir()
                  if p.is_file() and _RECORDING_FILE.fullmatch(p.name) and p.resolve() not in stored)


def remove_unstored_recordings(run_dir):
    """Remove `unstored_recordings` of ``run_dir`` (a campaign's folder); returns how many."""
    found = unstored_recordings(run_dir)
    for path in found:
        path.unlink(missing_ok=True)
    return len(found)


def rerecord(scenario, method, index, seed, out, streams=None, seed_info=None):
    """Run episode ``index`` of ``method`` and write its ``.mcap`` and ``.rrd`` under ``out``;
    returns ``(result, {format: path})`` (no files when the episode failed).  An ``out`` that
    cannot be written, or that holds a campaign store (whose recordings the store points to: a
    re-recorded episode of another seed or scenario would replace them), is a `UsageError`, raised
    before the episode runs.  ``streams``: the noise of an importance-sampled episode
    (`montecarlo.runs.rare.weighted_streams`), ``seed_info`` what the recording says of it besides
    the seed and index."""
    if has_store(out):
        raise UsageError(f"--out {out}: holds a campaign store ({STORE_FILENAME}); a record folder is separate "
                         "from a campaign's, choose another --out")
    writable_folder(out, "--out")
    result = run_episode(scenario, method, index, seed, keep_plans=True, streams=streams)
    if result.status != "ok":
        return result, {}
    paths = record_episode(out, scenario, result,
                           seed_info={"seed": int(seed), "index": int(index), **(seed_info or {})})
    return result, paths
