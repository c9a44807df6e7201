"""The physical limit (trajectory optimisation): a case with a known answer, every point
witnessed by a re-simulation, and the cart-pole's figure from rest."""

import math

import numpy as np
import pytest

import plants
from rtctl.design.limit import LimitSolver, limit_along, limit_grid, plant_problem, problem

HORIZON = 3.0


def double_integrator():
    """x'' = u, |u| <= 1: the states that reach the origin within T are those whose
    minimum time (bang-bang, one switch) is at most T."""
    import casadi as ca

    return problem("double integrator", lambda x, u: ca.vertcat(x[1], u[0]), u_max=[1.0],
                   x_max=[math.inf, math.inf], x_scale=[1.0, 1.0], horizon_s=HORIZON, intervals=60,
                   tol=[1e-3, 1e-3])


def minimum_time(x, v):
    if x > -v * abs(v) / 2:
        return v + 2 * math.sqrt(v * v / 2 + x)
    return -v + 2 * math.sqrt(v * v / 2 - x)


def test_double_integrator_region_is_the_minimum_time_set():
    solver = LimitSolver(double_integrator())
    h = HORIZON / 60
    rng = np.random.default_rng(0)
    checked = 0
    for _ in range(40):
        x, v = rng.uniform(-3, 3), rng.uniform(-3, 3)
        t = minimum_time(x, v)
        if abs(t - HORIZON) < 4 * h:
            continue  # within the grid's switching error of the boundary
        pt, _ = solver.point(np.array([x, v]))
        assert pt.feasible == (t < HORIZON), (x, v, t, pt)
        if pt.feasible:
            assert pt.resimulated and pt.note == "re-simulated"
        checked += 1
    assert checked >= 25


@pytest.mark.heavy
def test_double_integrator_along_a_direction_and_on_a_grid():
    solver = LimitSolver(double_integrator())
    # from rest at x0: t* = 2 sqrt(x0) <= T  =>  x0 <= T^2 / 4
    r = limit_along(solver, np.array([1.0, 0.0]), lo=0.0, hi=1.0, iters=12)
    assert r.scale <= HORIZON**2 / 4 <= r.infeasible_above + 0.1
    assert abs(r.scale - HORIZON**2 / 4) < 0.15
    q = np.linspace(-2.0, 2.0, 9)
    p = np.linspace(-2.0, 2.0, 9)
    grid = limit_grid(solver, 1, 0, q, p)
    truth = np.array([[minimum_time(a, b) < HORIZON for b in p] for a in q])
    band = np.array([[abs(minimum_time(a, b) - HORIZON) < 0.25 for b in p] for a in q])
    assert np.array_equal(grid.feasible[~band], truth[~band])
    assert grid.solves < q.size * p.size  # the rows' intervals and the symmetry spare solves


def test_an_infeasible_point_is_not_counted_and_says_why():
    solver = LimitSolver(double_integrator())
    pt, _ = solver.point(np.array([3.0, 3.0]))  # t* = 3 + 2 sqrt(7.5) > T
    assert not pt.feasible and not pt.resimulated and pt.note == "no input history found"


def test_cartpole_limit_from_rest_with_the_rail():
    """Measured outside the project by direct collocation: 0.229 rad with the rail."""
    plant = plants.get("cartpole")
    solver = LimitSolver(plant_problem(plant, input_limit=(6.0,), horizon_s=4.0, intervals=80))
    r = limit_along(solver, np.eye(4)[1], lo=0.2, hi=0.25, iters=6)
    assert 0.225 <= r.scale <= 0.2295
    pt, _ = solver.point(r.scale * np.eye(4)[1])
    assert pt.feasible and pt.resimulated  # the replay on the compiled plant confirms it


@pytest.mark.slow
def test_cartpole_grid_rows_are_intervals():
    """The row walk of limit_grid assumes each row's feasible set is one interval: checked
    against every point of the cart-pole's 25 x 25 grid solved on its own."""
    plant = plants.get("cartpole")
    solver = LimitSolver(plant_problem(plant, input_limit=(6.0,), horizon_s=4.0, intervals=80))
    q = np.linspace(-0.3, 0.3, 25)
    p = np.linspace(-1.5, 1.5, 25)
    walked = limit_grid(solver, 2, 1, q, p)
    full = np.zeros_like(walked.feasible)
    for i, a in enumerate(q):
        for j, b in enumerate(p):
            full[i, j] = solver.point(np.array([0.0, a, 0.0, b]))[0].feasible
    assert np.array_equal(walked.feasible, full)
    assert 0.48 < walked.share < 0.54


def _canned_limit(monkeypatch, solve: bool) -> list:
    """compute_limit with the limit module's disk cache replaced: on a hit (``solve`` False)
    nothing builds the solver; on a miss the grid builds it (a stand-in: no IPOPT)."""
    import types

    from rtctl.design import limit as limit_module

    built: list = []

    class FakeSolver:
        def __init__(self, problem):
            built.append(problem)

    along = {"scale": 0.228, "infeasible_above": 0.229, "solves": 9, "note": ""}
    point = {"feasible": True, "resimulated": True, "program_error": 0.0, "note": "re-simulated"}
    grid = types.SimpleNamespace(share=0.51, solves=79, program_only=0)

    def kept(value):
        return lambda key, what, compute: value

    def kept_grid(problem, n, index, q, p, progress=None, solver=None):
        if solve:
            solver()
        return grid

    monkeypatch.setattr(limit_module, "LimitSolver", FakeSolver)
    monkeypatch.setattr(limit_module, "cached", kept(along))
    monkeypatch.setattr(limit_module, "cached_point", kept(point))
    monkeypatch.setattr(limit_module, "cached_limit_grid", kept_grid)
    return built


@pytest.mark.parametrize("solve", [False, True])
def test_the_limit_summary_says_whether_it_came_from_the_cache(monkeypatch, solve):
    """A recertified file's limit is read from the disk cache in a fraction of a second: its
    summary must say so, not pass the read off as the trajectory optimisation's cost."""
    from rtctl.design.run import TuneRequest, compute_limit, make_plan

    built = _canned_limit(monkeypatch, solve)
    _, summary = compute_limit(make_plan(TuneRequest(plant="cartpole")))
    assert summary["from_cache"] is (not solve)
    assert len(built) == (1 if solve else 0)
    assert summary["grid_share"] == 0.51 and summary["largest_theta0"] == 0.228
