"""The planner's own entry refuses a problem no solve could mean, with one message naming the field
(`cilqg.problem.Problem`): before, ``p = 1`` or a zero wheelbase ended in a division by zero, or in
a plan with a ``numerical_failure``, and a zero or negative step in a plan that said ``converged``."""
import dataclasses

import numpy as np
import pytest

from cilqg.problem import solve
from scenarios.loader import load


@pytest.fixture(scope="module")
def problem():
    return load("two-static").problem()


@pytest.mark.parametrize("field, value, message", [
    ("p", 1.0, "Problem.p = 1.0: the chance level must be in (0.5, 1)"),
    ("p", 0.5, "Problem.p = 0.5"),
    ("p", float("nan"), "Problem.p = nan"),
    ("dt", 0.0, "Problem.dt = 0.0: must be positive and finite"),
    ("dt", -0.2, "Problem.dt = -0.2"),
    ("wheelbase", 0.0, "Problem.wheelbase = 0.0"),
    ("wheelbase", float("inf"), "Problem.wheelbase = inf"),
    ("x0", np.zeros(3), "Problem.x0 has shape (3,); expected (4,)"),
    ("cov0", np.eye(3), "Problem.cov0 has shape (3, 3)"),
    ("ref", np.zeros((1, 4)), "Problem.ref has shape (1, 4); expected (N+1, 4) with a horizon N >= 1"),
    ("Q", np.zeros((3, 4, 4)), "Problem.Q has shape (3, 4, 4); expected (51, 4, 4)"),
    ("sigma_w", np.eye(4), "Problem.sigma_w has shape (4, 4); expected (2, 2)"),
    ("accel_bounds", np.zeros(3), "Problem.accel_bounds has shape (3,)"),
])
def test_a_problem_no_solve_could_mean_is_refused_naming_its_field(problem, field, value, message):
    with pytest.raises(ValueError) as err:
        dataclasses.replace(problem, **{field: value})
    assert str(err.value).startswith(message)


def test_a_valid_problem_is_accepted_and_solves(problem):
    again = dataclasses.replace(problem, p=0.95, dt=0.1)
    assert solve(again, "cilqg").status == "converged"
