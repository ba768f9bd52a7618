"""``cilqg report DIR``: the validation report of a campaign, from its store; ``cilqg compare DIR...``:
methods of several campaigns side by side."""
import os

from ..errors import UsageError
from ..reporting.data import stored_scenario
from ..reporting.report import FORMATS, write_report
from ..results.compare import compare_runs, format_comparison
from ..results.store import has_store
from .jsonout import json_text


def add_report_arguments(p):
    p.add_argument("dir", metavar="DIR", help="run directory of a campaign (holds its campaign.sqlite)")
    p.add_argument("--format", default="md", choices=FORMATS, help="report.md (default) or report.html")
    p.add_argument("--no-screenshots", action="store_true",
                   help="do not render the worst episodes' recordings with the Rerun viewer")
    p.add_argument("--screenshot-timeout", type=float, default=60.0, metavar="S",
                   help="seconds allowed per viewer screenshot (default 60)")


def run_report(args):
    if not 0 < args.screenshot_timeout < float("inf"):  # NaN fails the comparison too
        raise UsageError(f"--screenshot-timeout must be a positive number of seconds, got {args.screenshot_timeout}")
    path = write_report(args.dir, fmt=args.format, screenshots=not args.no_screenshots,
                        screenshot_timeout=args.screenshot_timeout)
    print(path)
    return 0


# ------------------------------------------------------------------ compare
def add_compare_arguments(p):
    p.add_argument("dirs", metavar="DIR", nargs="+", help="run directories of campaigns (each holds its campaign.sqlite)")
    p.add_argument("--json", action="store_true", help="print the rows as a JSON list")


def _scenario_of(meta):
    scenario = stored_scenario(meta)
    if scenario is None:
        raise UsageError(f"compare: the run of scenario {meta.get('scenario_name')!r} has no readable scenario text")
    return scenario


def run_compare(args):
    seen = {}
    for d in args.dirs:
        if not has_store(d):
            what = "a file, not a run directory or a campaign store" if os.path.isfile(d) else \
                "no campaign store (campaign.sqlite) there"
            raise UsageError(f"compare: {d}: {what}")
        key = os.path.realpath(d)
        if key in seen:
            raise UsageError(f"compare: {d}: the same run directory as {seen[key]} (each run is compared once)")
        seen[key] = d
    rows = compare_runs(args.dirs, _scenario_of)
    print(json_text(rows, indent=1) if args.json else format_comparison(rows))
    return 0
