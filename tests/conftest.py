"""Shared fixtures: scenario texts built from one base, the built-in scenarios, markers.

Markers (registered in pyproject.toml; the README's test command runs them all):
``slow`` — runs campaigns or many closed-loop episodes (seconds each); ``viewer`` — starts the real
Rerun viewer headless (needs a Vulkan device: Mesa's lavapipe on a CPU-only machine).
Select with ``pytest -m "not slow"`` for a quick loop.
"""
import re

import pytest

from scenarios.loader import BUILTIN_DIR, load, loads

_SECTIONS = {
    "vehicle": "wheelbase = 2.5\nlength = 4.0\nwidth = 1.8",
    "noise": "actuator_std = [0.3, 0.02]\nmeasurement_std = [0.1, 0.1, 0.05, 0.02]",
    "initial": "mean = [0.0, 0.0, 6.0, 0.0]\nstd = [0.1, 0.1, 0.1, 0.01]",
    "reference": "speed = 6.0\npoints = [[0.0, 0.0], [200.0, 0.0]]",
    "bounds": "accel = [-4.0, 2.0]\ncurvature = [-0.2, 0.2]",
}


def without_retry(problem):
    """``problem`` whose cold solve makes the cold runs of a replan: without the stronger phase I that
    a cold solve stopping before an obstacle is retried with (`cilqg.problem.strong_retry`)."""
    from dataclasses import replace
    return replace(problem, settings=replace(problem.settings, strong_retry=False))


def scenario_toml(name="test", p=0.98, horizon=20, dt=0.2, extra="", **sections):
    """A valid scenario file's text: the shared base sections, each replaceable by a keyword
    (``noise="actuator_std = ..."``), with ``extra`` TOML (obstacles, episode, solver) appended."""
    body = {**_SECTIONS, **sections}
    parts = [f'name = "{name}"', f"p = {p}", f"horizon = {horizon}", f"dt = {dt}"]
    parts += [f"[{key}]\n{value}" for key, value in body.items()]
    return "\n".join(parts) + "\n" + extra.strip() + "\n"


#: A straight, empty road: the belief and the filter with nothing to avoid.
OPEN_ROAD = scenario_toml(
    "open-road", horizon=20,
    noise="actuator_std = [0.2, 0.01]\nmeasurement_std = [0.2, 0.2, 0.1, 0.03]",
    initial="mean = [0.0, 0.0, 5.0, 0.0]\nstd = [0.3, 0.3, 0.2, 0.03]",
    reference="speed = 5.0\npoints = [[0.0, 0.0], [500.0, 0.0]]",
    extra="[episode]\nsteps = 25")

#: A short gap between two boxes, reached within a few steps: cheap campaigns with violations.
SHORT_GAP = scenario_toml(
    "short-gap", p=0.9,
    initial="mean = [18.0, 0.0, 6.0, 0.0]\nstd = [0.1, 0.1, 0.1, 0.01]",
    extra="""
[[obstacles]]
vertices = [[25.0, 2.2], [31.0, 2.2], [31.0, 6.0], [25.0, 6.0]]
margin = 1.0
[[obstacles]]
vertices = [[25.0, -6.0], [31.0, -6.0], [31.0, -0.8], [25.0, -0.8]]
margin = 1.0
""")


@pytest.fixture(scope="session")
def open_road():
    return loads(OPEN_ROAD, "<open-road>")


@pytest.fixture(scope="session", params=["two-static", "curved-static", "dynamic", "two-static-999"])
def builtin(request):
    """Each built-in scenario in turn."""
    return load(request.param)


def short_two_static(folder, steps=8, horizon=20, name="small.toml", subs=()):
    """two-static with a ``horizon``-step horizon and ``steps``-step episodes, written to
    ``folder/name`` (``subs``: more ``(pattern, replacement)`` edits of the text); returns the path."""
    text = (BUILTIN_DIR / "two-static.toml").read_text()
    text, n_h = re.subn(r"(?m)^horizon = 50\b", f"horizon = {horizon}", text)
    text, n_s = re.subn(r"(?m)^steps = \d+\b", f"steps = {steps}", text)
    assert n_h == 1 and n_s == 1
    for pattern, replacement in subs:
        text, n = re.subn(pattern, replacement, text)
        assert n == 1, pattern
    path = folder / name
    path.write_text(text)
    return str(path)


@pytest.fixture(scope="session")
def small_scenario(tmp_path_factory):
    """two-static with a 20-step horizon and 10-step episodes, starting close to the gap so that ten
    steps reach it: some episodes violate, some do not."""
    return short_two_static(tmp_path_factory.mktemp("short-scenario"), steps=10, name="short.toml",
                            subs=[(r"(?m)^mean = \[0\.0, 0\.0, 6\.0, 0\.0\]", "mean = [14.0, 0.0, 6.0, 0.0]")])


@pytest.fixture(scope="session")
def scenario_file(tmp_path_factory):
    """two-static with a 20-step horizon and 8-step episodes."""
    return short_two_static(tmp_path_factory.mktemp("scenario"))
