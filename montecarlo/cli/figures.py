"""``cilqg figures``: the paper's Fig. 2-5 for the built-in scenarios."""
from cilqg.problem import METHODS
from scenarios.loader import builtin_names

from ..errors import UsageError
from ..names import comma_names
from ..reporting.figures import DEFAULT_OUT, FIGURES, write_figures
from ..files import writable_folder
from ..words import signed


def add_figures_arguments(p):
    p.add_argument("--out", default=DEFAULT_OUT, metavar="DIR",
                   help=f"folder for the PNGs and figures.json (default {DEFAULT_OUT})")
    p.add_argument("--scenarios", metavar="A,B,...",
                   help="comma-separated built-in scenario names (default: all); a figure is drawn when its "
                        "scenario is selected")


def _scenario_names(text):
    known = builtin_names()
    if text is None:
        return list(known)
    names = comma_names(text, "--scenarios", "scenario")
    for name in names:
        if name not in known:
            raise UsageError(f"--scenarios: unknown scenario {name!r} (the figures are the built-ins': "
                             f"choose from {', '.join(known)})")
    return names


def _table(results):
    lines = [f"{'scenario':14s} {'method':11s} {'status':15s} {'solve_ms':>9s} {'chance':>8s} {'control':>8s} "
             f"{'v_min':>6s}"]
    for sc_name, per in results.items():
        for m in METHODS:
            if m not in per:
                continue
            r = per[m]
            lines.append(f"{sc_name:14s} {m:11s} {r['status']:15s} {r['solve_ms']:9.2f} "
                         f"{signed(r['chance_margin'], 3):>8s} {signed(r['control_margin']):>8s} {r['min_speed']:6.2f}")
    return "\n".join(lines)


def run_figures(args):
    names = _scenario_names(args.scenarios)
    writable_folder(args.out, "--out")   # before minutes of solving
    written, json_path, results = write_figures(names, args.out)
    print(_table(results))
    print("chance/control: largest chance-constraint value with the closed-loop belief (<= 0: holds as planned)")
    for w in written + [json_path]:
        print(f"wrote {w}")
    if not written:
        print("no figure uses the selected scenarios (figures: "
              + ", ".join(f"{f} <- {s}" for f, s, _ in FIGURES) + ")")
    return 0
