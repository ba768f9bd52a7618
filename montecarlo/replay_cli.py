"""``cilqg record`` (re-run one episode from its seed, logged) and ``cilqg replay`` (open it).

An episode is reproducible from (scenario, method, index, seed) alone: its noise streams are
spawned from ``SeedSequence(seed)`` by the index (`montecarlo.simulator.episode_streams`).  So an
episode found in a ``--log none`` campaign gets its replay by ``cilqg record`` with the campaign's
seed, and the re-recorded episode equals the campaign's rows for it.
"""
import time
from pathlib import Path


def add_record_arguments(p):
    p.add_argument("scenario", help="built-in scenario name or path to a .toml file")
    p.add_argument("--method", required=True)
    p.add_argument("--episode", type=int, required=True, help="episode index in the campaign")
    p.add_argument("--seed", type=int, required=True, help="the campaign's --seed")
    p.add_argument("--out", default=None, help="folder (default logs/record-<scenario>); files go to OUT/episodes/")


def record(scenario, method, index, seed, out):
    """Run episode ``index`` of ``method`` and write its ``.mcap`` and ``.rrd``; returns (result, paths)."""
    from .episode import run_episode
    from .recorders import record_episode
    result = run_episode(scenario, method, index, seed, keep_plans=True)
    if result.status != "ok":
        return result, {}
    paths = record_episode(out, scenario, result, seed_info={"seed": int(seed), "index": int(index)})
    return result, paths


def run_record(args):
    from scenarios.loader import load
    from .cli import UsageError
    from .planning_cli import method_names
    (method,) = method_names(args.method)
    if args.episode < 0:
        raise UsageError(f"--episode must be >= 0 (got {args.episode})")
    if args.seed < 0:
        raise UsageError(f"--seed must be >= 0 (got {args.seed})")
    sc = load(args.scenario)
    out = Path(args.out) if args.out else Path("logs") / f"record-{sc.name}"
    t0 = time.perf_counter()
    result, paths = record(sc, method, args.episode, args.seed, out)
    if result.status != "ok":
        print(result.error)
        raise UsageError(f"episode {args.episode} of {method} failed; nothing recorded")
    print(f"{sc.name} / {method} episode {args.episode} (seed {args.seed}): {len(result.steps)} steps, "
          f"violation {'yes' if result.any_violation else 'no'}, collision {'yes' if result.any_collision else 'no'}, "
          f"{time.perf_counter() - t0:.1f} s")
    for fmt, path in paths.items():
        print(f"  {fmt}: {path}")
    return 0


def add_replay_arguments(p):
    p.add_argument("dir", help="a campaign folder (with its store) or a `cilqg record` folder")
    p.add_argument("--episode", type=int, default=None, help="episode index (default: the first violating one)")
    p.add_argument("--method", default=None, help="method (default: any)")
    p.add_argument("--print", action="store_true", help="only print the paths of the .rrd and .mcap files")
    p.add_argument("--screenshot", metavar="FILE.png", default=None,
                   help="render the recording headless in the real Rerun viewer and write the picture")


def _candidates(run_dir, method):
    """``(method, index, violating, rrd, mcap)`` of the recorded episodes, violating ones first."""
    from .store import Store, has_store
    rows = []
    if has_store(run_dir):
        with Store(run_dir) as store:
            for r in store.episode_rows(method):
                if r.get("rrd") or r.get("mcap"):
                    rows.append((r["method"], r["idx"], bool(r["any_violation"] or r["any_collision"]),
                                 r.get("rrd"), r.get("mcap")))
    else:
        for rrd in sorted((Path(run_dir) / "episodes").glob("*.rrd")):
            m, _, idx = rrd.stem.rpartition("-")
            if (method is None or m == method) and idx.isdigit():
                mcap = rrd.with_suffix(".mcap")
                rows.append((m, int(idx), False, str(rrd), str(mcap) if mcap.exists() else None))
    rows.sort(key=lambda r: (not r[2], r[0], r[1]))
    return rows


def run_replay(args):
    from .cli import UsageError
    from .replay import ScreenshotUnavailable, open_viewer, screenshot
    if args.method is not None:
        from .planning_cli import method_names
        method_names(args.method)
    run_dir = Path(args.dir)
    if not run_dir.is_dir():
        raise UsageError(f"no such folder: {run_dir}")
    rows = _candidates(run_dir, args.method)
    if args.episode is not None:
        rows = [r for r in rows if r[1] == args.episode]
    if not rows:
        which = f" episode {args.episode}" if args.episode is not None else ""
        raise UsageError(f"{run_dir}: no recorded{which} episode"
                         f"{' of ' + args.method if args.method else ''} (campaigns log with --log; "
                         f"`cilqg record` re-runs one episode from its seed)")
    method, index, violating, rrd, mcap = rows[0]
    if args.print:
        print(f"rrd: {rrd}\nmcap: {mcap}")
        return 0
    if args.screenshot:
        try:
            screenshot(rrd, args.screenshot)
        except ScreenshotUnavailable as err:
            raise UsageError(f"no screenshot: {err}") from None
        print(f"{method} episode {index}: {args.screenshot}")
        return 0
    launched = open_viewer(rrd)
    if not launched:
        print(f"cannot start the Rerun viewer ({launched.reason}); the recordings are:\n  rrd: {rrd}\n  mcap: {mcap}")
        return 0
    print(f"{method} episode {index}{' (violating)' if violating else ''}: viewer started on {rrd}")
    return 0
