"""CILQG: chance-constrained belief-space planning with a constrained iterative LQG (Algorithm 1).

    from cilqg import Problem, solve, shift
    problem = Problem(...)                                 # or scenarios.loader.load("two-static").problem()
    plan = solve(problem, "cilqg")                         # or any name of METHODS
    plan = solve(problem, "cilqg", warm_start=shift(plan.controls))

`Problem` is one planning problem, `SolverSettings` its barrier schedule and iteration limits,
`Plan` what a solve returns, `METHODS` the four methods of Sec. V and CILQG-CL (configurations of one solver).
"""
from .problem import METHODS, Plan, Problem, SolverSettings, shift, solve

__all__ = ["METHODS", "Plan", "Problem", "SolverSettings", "shift", "solve"]
