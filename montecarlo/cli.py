"""The ``cilqg`` command line.

Each subcommand lives in its own module, which provides ``add_arguments(parser)`` and
``run(args) -> int``; they are imported only when used.  A user error (bad flag, unknown scenario
or method, malformed file, impossible value) raises `UsageError` or `ScenarioError` and ends in one
line on stderr and exit status 2, with nothing half-written.
"""
import argparse
import importlib
import sys

SUBCOMMANDS = (
    # name, module, help
    ("scenarios", "montecarlo.planning_cli", "list the built-in scenarios"),
    ("check", "montecarlo.planning_cli", "validate a scenario file"),
    ("plan", "montecarlo.planning_cli", "one plan from a scenario's initial belief"),
    ("figures", "montecarlo.figures", "the paper's Fig. 2-5 for the built-in scenarios"),
    ("bench", "montecarlo.bench", "Table I protocol: solve times of every method and scenario"),
    ("validate", "montecarlo.campaign", "closed-loop Monte Carlo validation campaign"),
    ("record", "montecarlo.replay_cli", "re-run one episode from its seed, with logging"),
    ("replay", "montecarlo.replay_cli", "open a logged episode in the Rerun viewer"),
    ("report", "montecarlo.report", "validation report (markdown/html + plots) from a campaign store"),
    ("profile", "montecarlo.profiling", "split a solve into its phases"),
)


class UsageError(Exception):
    """A mistake of the user's: reported as one line, exit status 2."""


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line instead of usage + message
        raise UsageError(f"{self.prog}: {message}")


def build_parser(command=None):
    """The parser; only the module of ``command`` (the chosen subcommand) is imported."""
    parser = _Parser(prog="cilqg", description="Chance-constrained belief-space planning (CILQG) "
                                               "and its closed-loop Monte Carlo validation.")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)
    for name, module, help_text in SUBCOMMANDS:
        p = sub.add_parser(name, help=help_text, description=help_text)
        if name == command:
            mod = importlib.import_module(module)
            getattr(mod, f"add_{name}_arguments")(p)
            p.set_defaults(_run=getattr(mod, f"run_{name}"))
    return parser


def main(argv=None):
    from scenarios.loader import ScenarioError
    argv = sys.argv[1:] if argv is None else list(argv)
    command = next((a for a in argv if not a.startswith("-")), None)
    try:
        args = build_parser(command).parse_args(argv)
        return int(args._run(args) or 0)
    except (UsageError, ScenarioError) as err:
        print(f"cilqg: error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("cilqg: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # e.g. `cilqg bench | head`: the reader left, nothing to report
        sys.stderr.close()
        return 0


if __name__ == "__main__":
    from montecarlo.cli import main as _main  # the package's module, so its error classes are the ones raised
    sys.exit(_main())
