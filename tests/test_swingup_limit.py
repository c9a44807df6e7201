"""The swing-up limit (minimum time from hanging to upright): the bisection on a case with
a known answer, the cart-pole's bracket and its re-simulated witness, monotone in the travel."""

import math

import numpy as np
import pytest

import plants
from rtctl.design import limit as limit_module
from rtctl.design.limit import MARGIN, problem
from rtctl.design.swingup_limit import min_horizon, swingup_min_time

FORCE = 6.0
COARSE = {"intervals": 30, "tol_s": 0.1}  # the cart-pole at a test's cost (the docs' figures: 60, 0.05 s)


def double_integrator(T: float):
    import casadi as ca

    return problem("double integrator", lambda x, u: ca.vertcat(x[1], u[0]), u_max=[1.0],
                   x_max=[math.inf, math.inf], x_scale=[1.0, 1.0], horizon_s=T, intervals=40, tol=[1e-3, 1e-3])


def test_double_integrator_minimum_time_is_bracketed():
    """x'' = u, |u| <= 1, from x = -1 at rest to 0 at rest: bang-bang, exactly 2 s (the
    program's inputs are MARGIN inside the limit: 2 / sqrt(MARGIN) for it)."""
    lines: list[str] = []
    r = min_horizon(double_integrator, np.array([-1.0, 0.0]), lo_s=1.25, hi_s=3.1, tol_s=0.02, progress=lines.append)
    assert r.infeasible_s is not None and r.feasible_s is not None
    assert r.feasible_s - r.infeasible_s <= 0.02
    assert 2.0 <= r.feasible_s <= 2.0 / math.sqrt(MARGIN) + 0.02   # no witness below the true minimum
    assert r.infeasible_s <= 2.0 / math.sqrt(MARGIN)               # nor a verdict above the program's own
    assert r.point is not None and r.point.resimulated
    assert len(lines) == len(r.steps) and any("infeasible" in s for s in lines)
    # the bang-bang witness: full thrust, then full brake
    u = r.point.u[:, 0]
    assert u[0] > 0.95 and u[-1] < -0.95


@pytest.fixture(scope="module")
def cartpole_limits(tmp_path_factory):
    """The cart-pole at 0.5 m and 0.42 m, kept in a cache of the test's own."""
    plant = plants.get("cartpole")
    cache = tmp_path_factory.mktemp("swingup_cache")
    with pytest.MonkeyPatch.context() as mp:
        real = limit_module._cache_path
        mp.setattr(limit_module, "_cache_path", lambda key, what: cache / real(key, what).name)
        out = {travel: swingup_min_time(plant, force_limit_n=FORCE, travel_limit_m=travel, **COARSE)
               for travel in (0.5, 0.42)}
        again = swingup_min_time(plant, force_limit_n=FORCE, travel_limit_m=0.5, **COARSE)
    return out, again


def _check_witness(r, travel):
    assert r.time_s[-1] == pytest.approx(r.feasible_s, abs=1e-9)
    assert r.peak_force_n <= FORCE + 1e-12 and r.peak_travel_m <= travel
    assert np.all(np.abs(r.force_n) <= FORCE + 1e-12) and np.all(np.abs(r.states[:, 0]) <= travel)
    assert r.states[0] == pytest.approx([0.0, math.pi, 0.0, 0.0])
    end = r.states[-1]
    upright = min(abs(end[1]), abs(end[1] - 2 * math.pi))
    assert abs(end[0]) < 0.01 and upright < 0.01 and np.all(np.abs(end[2:]) < 0.05)
    # it is a swing-up: the pendulum passes through more than half a turn
    assert np.ptp(r.states[:, 1]) > math.pi * 0.99


@pytest.mark.heavy
def test_cartpole_swingup_with_the_rail(cartpole_limits):
    (limits, again) = cartpole_limits
    r = limits[0.5]
    assert r.infeasible_s is not None and r.feasible_s is not None
    assert r.feasible_s - r.infeasible_s <= COARSE["tol_s"]
    assert 3.0 <= r.infeasible_s < r.feasible_s <= 3.5
    _check_witness(r, 0.5)
    assert not r.from_cache and again.from_cache
    assert again.feasible_s == r.feasible_s and np.array_equal(again.states, r.states)


def test_a_tighter_travel_limit_is_never_faster(cartpole_limits):
    (limits, _) = cartpole_limits
    tight, loose = limits[0.42], limits[0.5]
    _check_witness(tight, 0.42)
    # the tight witness is admissible for the loose limit: it may not beat the loose verdict
    assert tight.feasible_s > loose.infeasible_s
    assert tight.feasible_s >= loose.feasible_s - COARSE["tol_s"]
