"""``cilqg record`` (re-run one episode from its seed, logged) and ``cilqg replay`` (open it)."""
import time
from pathlib import Path

from scenarios.loader import load

from ..errors import UsageError
from ..files import png_file
from ..names import method_names
from ..recording.catalog import recorded_episodes, rerecord
from ..recording.focus import first_violation
from ..recording.viewer import ScreenshotUnavailable, open_viewer, screenshot
from ..results.store import has_store
from ..runs.campaign import MAX_EPISODES
from ..runs.importance import PILOT_FIRST_INDEX, read_proposal
from ..runs.rare import weighted_streams
from ..runs.rundir import safe_component
from ..warmup import warm_up


# ------------------------------------------------------------------ record
def add_record_arguments(p):
    p.add_argument("scenario", help="built-in scenario name or path to a .toml file")
    p.add_argument("--method", required=True, help="the method whose episode is re-run")
    p.add_argument("--episode", type=int, required=True, help="episode index in the campaign")
    p.add_argument("--seed", type=int, required=True, help="the campaign's --seed")
    p.add_argument("--out", default=None, help="folder (default logs/record-<scenario>, the name made a safe folder "
                                               "name), not a campaign's; files go to OUT/episodes/")
    p.add_argument("--proposal", default=None, metavar="FILE",
                   help="an --estimator is campaign's proposal-<method>.json: re-run the episode as that campaign "
                        "drew it (its importance-sampled noise)")


def run_record(args):
    (method,) = method_names(args.method, flag="--method", allow_many=False)
    if not 0 <= args.episode < PILOT_FIRST_INDEX + MAX_EPISODES:
        raise UsageError(f"--episode must be in [0, {PILOT_FIRST_INDEX + MAX_EPISODES:,}) (a campaign's episodes are "
                         f"below {MAX_EPISODES:,}, an --estimator is pilot's from {PILOT_FIRST_INDEX:,}), "
                         f"got {args.episode}")
    if args.seed < 0:
        raise UsageError(f"--seed must be >= 0 (got {args.seed})")
    sc = load(args.scenario)
    streams, info = None, None
    if args.proposal is not None:
        aim = read_proposal(args.proposal, sc, method, seed=args.seed, episode=args.episode)
        ws = weighted_streams(sc, aim.proposal, args.seed, args.episode)
        streams, info = ws.streams, {"proposal_sha256": aim.sha256, "component": int(ws.component)}
    out = Path(args.out) if args.out else Path("logs") / f"record-{safe_component(sc.name)}"
    warm_up(sc.problem(), method)  # the recording's solve times leave out loading the kernels
    t0 = time.perf_counter()
    try:
        result, paths = rerecord(sc, method, args.episode, args.seed, out, streams=streams, seed_info=info)
    except OSError as err:
        raise UsageError(f"--out {out}: cannot write the recording ({err.strerror or err})") from None
    if result.status != "ok":
        print(result.error)
        raise UsageError(f"episode {args.episode} of {method} failed; nothing recorded")
    weighted = "" if info is None else f", importance-sampled (component {info['component']})"
    print(f"{sc.name} / {method} episode {args.episode} (seed {args.seed}{weighted}): {len(result.steps)} steps, "
          f"violation {'yes' if result.any_violation else 'no'}, collision {'yes' if result.any_collision else 'no'}, "
          f"{time.perf_counter() - t0:.1f} s")
    for fmt, path in paths.items():
        print(f"  {fmt}: {Path(path).resolve()}")
    return 0


# ------------------------------------------------------------------ replay
def add_replay_arguments(p):
    p.add_argument("dir", help="a campaign folder (with its store) or a `cilqg record` folder")
    p.add_argument("--episode", type=int, default=None, help="episode index (default: the first violating one)")
    p.add_argument("--method", default=None, help="method (default: any)")
    p.add_argument("--print", action="store_true", help="only print the paths of the .rrd and .mcap files")
    p.add_argument("--screenshot", metavar="FILE.png", default=None,
                   help="render the recording headless in the real Rerun viewer and write the picture (of its "
                        "first violation, if it has one: the time cursor on that step, the scene framed on it)")


def run_replay(args):
    if args.method is not None:
        method_names(args.method, flag="--method", allow_many=False)
    if args.screenshot is not None:
        if args.print:
            raise UsageError("--print and --screenshot: give one (--print only prints the recordings' paths)")
        png_file(args.screenshot, "--screenshot")
    run_dir = Path(args.dir)
    if run_dir.is_file() and has_store(run_dir):  # a campaign's store file names its run directory
        run_dir = run_dir.parent
    elif run_dir.exists() and not run_dir.is_dir():
        raise UsageError(f"{run_dir}: a file, not a run directory or a campaign store")
    elif not run_dir.is_dir():
        raise UsageError(f"no such folder: {run_dir}")
    rows = recorded_episodes(run_dir, args.method)
    if args.episode is not None:
        rows = [r for r in rows if r[1] == args.episode]
    if not rows:
        which = f"episode {args.episode}" if args.episode is not None else "episode"
        raise UsageError(f"{run_dir}: no recorded {which}"
                         f"{' of ' + args.method if args.method else ''} (campaigns log with --log; "
                         f"`cilqg record` re-runs one episode from its seed)")
    method, index, violating, rrd, mcap = rows[0]
    if args.print:
        print(f"rrd: {rrd}\nmcap: {mcap}")
        return 0
    if rrd is None:
        raise UsageError(f"{method} episode {index}: no .rrd recording (mcap: {mcap})")
    if args.screenshot is not None:
        return _replay_screenshot(method, index, rrd, args.screenshot)
    launched = open_viewer(rrd)
    if not launched:
        raise UsageError(f"cannot start the Rerun viewer ({launched.reason}); the recording is {rrd}"
                         f"{f' (and {mcap})' if mcap else ''}")
    print(f"{method} episode {index}{' (violating)' if violating else ''}: viewer started on {rrd}")
    return 0


def _replay_screenshot(method, index, rrd, png):
    """``replay --screenshot``: the recording's first violation (`first_violation`: the time cursor
    held at its step, the scene framed on the vehicle and that constraint), or the whole episode."""
    try:
        moment = first_violation(rrd)
    except (OSError, RuntimeError, ValueError) as err:
        raise UsageError(f"no screenshot: cannot read {rrd} ({err})") from None
    try:
        screenshot(rrd, png, step=None if moment is None else moment.step,
                   constraint=None if moment is None else moment.constraint)
    except ScreenshotUnavailable as err:
        raise UsageError(f"no screenshot: {err}") from None
    except OSError as err:
        raise UsageError(f"--screenshot {png}: cannot write ({err.strerror or err})") from None
    at = "" if moment is None else f" at step {moment.step} ({moment.constraint} violated by {moment.margin:.3f} m)"
    print(f"{method} episode {index}{at}: {Path(png).resolve()}")
    return 0
