"""The names a run is keyed by: the planning methods (checked once, here), the scenarios a flag lists and
the constraints.

Constraint names come from the planner (`cilqg.problem.state_constraint_names`, whose order is the
order of every margins array: static obstacles, moving obstacles, then the speed bound, and
`cilqg.problem.CONTROL_CONSTRAINT_NAMES`); nothing else spells them.
"""
from cilqg.problem import CONTROL_CONSTRAINT_NAMES, METHODS
from cilqg.problem import state_constraint_names as _planner_names
from scenarios.loader import ScenarioError, load

from .errors import UsageError

__all__ = ["comma_names", "load_scenarios", "method_names", "state_constraint_names", "CONTROL_CONSTRAINT_NAMES"]


def comma_names(text, flag, what):
    """The names of a comma-separated ``flag`` value (or a list), stripped, duplicates dropped; none, or an
    empty one (``a,,b``, a trailing comma), is a `UsageError` naming ``flag``."""
    raw = [] if text is None else text.split(",") if isinstance(text, str) else [str(m) for m in text]
    names = [m.strip() for m in raw]
    if not any(names):
        raise UsageError(f"{flag}: no {what} given")
    if not all(names):
        raise UsageError(f"{flag}: an empty {what} name in {text if isinstance(text, str) else ','.join(raw)!r}")
    return list(dict.fromkeys(names))


def load_scenarios(names, flag):
    """The scenarios of ``names`` (built-in names or file paths, `scenarios.loader.load`); an unknown name
    is a `UsageError` naming ``flag`` (a malformed file keeps its own message, naming its field)."""
    out = []
    for name in names:
        try:
            out.append(load(name))
        except ScenarioError as err:
            if err.field != "scenario":
                raise
            raise UsageError(f"{flag}: {err.message}") from None
    return out


def method_names(text, flag="--methods", allow_many=True):
    """The method names of a ``--method``/``--methods`` value (a comma-separated string or a list),
    duplicates dropped; an empty or unknown name is a `UsageError` naming ``flag`` and the choices."""
    names = comma_names(text, flag, "method")
    if not allow_many and len(names) > 1:
        raise UsageError(f"{flag}: one method expected, got {','.join(names)}")
    for name in names:
        if name not in METHODS:
            raise UsageError(f"{flag}: unknown method {name!r} (choose from {', '.join(METHODS)})")
    return names


def state_constraint_names(scenario, with_speed=False):
    """A scenario's state chance constraints in the order of the margins arrays (static obstacles,
    then moving ones; the hard speed bound last when ``with_speed``)."""
    names = _planner_names(len(scenario.obstacles), len(scenario.moving_obstacles))
    return names if with_speed else names[:-1]
