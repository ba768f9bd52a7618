"""The ``cilqg`` command line: the top floor of the project.

One thin adapter module per command group (parse, call one library function, print); nothing
below this package imports it.  A user error (bad flag, unknown scenario or method, malformed
file, impossible value) raises `montecarlo.errors.UsageError` or `scenarios.loader.ScenarioError`
and ends in one line on stderr and exit status 2, with nothing half-written.
"""
import argparse
import signal
import sys
import threading


def _interrupted_while_loading(signum, frame):
    """Ctrl-C while the command line loads (numpy, numba, the planner): one line and exit status 130."""
    print("cilqg: interrupted", file=sys.stderr)
    raise SystemExit(130)


_LOADING = threading.current_thread() is threading.main_thread()  # only there can a handler be set
if _LOADING and "__mp_main__" in sys.modules:
    # a campaign's worker process, started by multiprocessing, which runs the ``cilqg`` script again
    # as its ``__mp_main__`` (runpy holds it in sys.modules meanwhile): a Ctrl-C reaches it with the
    # campaign's process, which stops it (each had printed "cilqg: interrupted", or a traceback)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    _LOADING = False
_previous_handler = signal.signal(signal.SIGINT, _interrupted_while_loading) if _LOADING else None

from cilqg.interrupts import handling  # noqa: E402 (after the handler: these imports take seconds)
from scenarios.loader import ScenarioError  # noqa: E402

from .. import package_version  # noqa: E402
from ..errors import UsageError  # noqa: E402
from . import figures, optimality, planning, replay, report, timing, validate  # noqa: E402

if _LOADING:  # (None: a handler not set from Python, which Python cannot set back)
    signal.signal(signal.SIGINT, signal.default_int_handler if _previous_handler is None else _previous_handler)

#: name -> (adapter module, help); each module has ``add_<name>_arguments(p)`` and ``run_<name>(args)``.
SUBCOMMANDS = {
    "scenarios": (planning, "list the built-in scenarios"),
    "check": (planning, "validate a scenario file"),
    "plan": (planning, "one plan from a scenario's initial belief"),
    "figures": (figures, "the paper's Fig. 2-5 for the built-in scenarios"),
    "bench": (timing, "Table I protocol: solve times of every method and scenario"),
    "profile": (timing, "split a solve into its phases"),
    "optimality": (optimality, "each plan's cost next to the IPOPT optimum of its method's problem"),
    "validate": (validate, "closed-loop Monte Carlo validation campaign"),
    "record": (replay, "re-run one episode from its seed, with logging"),
    "replay": (replay, "open a logged episode in the Rerun viewer"),
    "report": (report, "validation report (markdown/html + plots) from a campaign store"),
    "compare": (report, "methods of several campaigns side by side (a Markdown table)"),
}


PROG = "cilqg"


class _Parser(argparse.ArgumentParser):
    """Its errors are one `UsageError` line: the message, after the command it is about."""

    def error(self, message):
        command = self.prog.removeprefix(PROG).strip()  # "" for the top-level parser
        raise UsageError(f"{command}: {message}" if command else message)


def build_parser():
    parser = _Parser(prog=PROG, description="Chance-constrained belief-space planning (CILQG) "
                                            "and its closed-loop Monte Carlo validation.")
    parser.add_argument("--version", action="version", version=f"{PROG} {package_version()}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True, parser_class=_Parser)
    parser.commands = {}  # name -> its parser
    for name, (module, help_text) in SUBCOMMANDS.items():
        p = parser.commands[name] = sub.add_parser(name, help=help_text, description=help_text)
        getattr(module, f"add_{name}_arguments")(p)
        p.set_defaults(_run=getattr(module, f"run_{name}"))
    return parser


def usage():
    """What ``cilqg`` without a command prints: the usage line and one line per command."""
    width = max(len(name) for name in SUBCOMMANDS)
    lines = [build_parser().format_usage().rstrip(), "", "commands:"]
    lines += [f"  {name:{width}s}  {help_text}" for name, (_, help_text) in SUBCOMMANDS.items()]
    lines += ["", f"`{PROG} COMMAND -h` describes the options of one."]
    return "\n".join(lines)


def main(argv=None):
    argv = sys.argv[1:] if argv is None else list(argv)
    if not argv:
        print(usage(), file=sys.stderr)
        return 2
    try:
        parser = build_parser()
        args, extra = parser.parse_known_args(argv)
        if extra:
            parser.commands[args.command].error(f"unrecognized arguments: {' '.join(extra)}")
        with handling(signal.SIGINT):  # Ctrl-C during a solve is raised when it returns (cilqg.interrupts)
            return int(args._run(args) or 0)
    except (UsageError, ScenarioError) as err:
        print(f"{PROG}: error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("cilqg: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # e.g. `cilqg bench | head`: the reader left, nothing to report
        sys.stderr.close()
        return 0
