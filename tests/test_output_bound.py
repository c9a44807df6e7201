"""The bounded output of the law (``hsat``: z1 = sigma(q2 - r) - s(h), s bounded by 1/hsat)
on the plant it was made for: the TORA from the book's condition (x = 1 m, theta = pi/3).

With h linear, z1 = 0 asks the rotor for an angle proportional to the platform's swing; a
1 m swing asks for more than a quarter turn, where the coupling m r cos(theta) and with it
psi vanish. Bounded, the rotor is asked at most 1/hsat (and where s saturates, psi tends to
1 whatever theta is), the swing is damped at the rate the
rotor's bounded reaction allows, and the law converges (in about 20 s, not 10: see
plants/tora.py). The shipped VTOL law converges from its book condition only with its bound.

(The shipped TORA law does not need the bound: given its 30 s, the search found a linear h
whose psi does not vanish on the way.)"""

import dataclasses
import math

import numpy as np
import pytest

import plants
from rtctl.controller.gains import Gains, load_controller
from rtctl.controller.kernel import load_kernel
from rtctl.controller.layout import STATUS_OK
from rtctl.sim.rollout import simulate

# gains rtctl tune found for the TORA before the bound existed (h linear)
LINEAR = Gains(K1=((-0.0860,),), K2=((-0.926,),), c1=2.54, c2=29.4, lam=0.0, sat=(0.129,), source="test")


@pytest.fixture(scope="module")
def tora():
    plant = plants.get("tora")
    return plant, load_kernel(plant)


def run(tora, gains, duration_s=30.0):
    plant, kernel = tora
    buf = kernel.new_buffer(gains)
    return simulate(kernel, buf, plant.initial_state(), duration_s=duration_s, rate_hz=1000.0)


def test_linear_h_drives_the_rotor_into_psi_zero_from_the_books_condition(tora):
    r = run(tora, LINEAR, duration_s=5.0)
    assert np.any(r.status != STATUS_OK)  # the run stopped: psi near-singular
    theta = r.states[:, 1]
    assert np.nanmax(np.abs(theta)) > math.pi / 2


@pytest.mark.parametrize("bound", [1.0, 1.4])
def test_bounded_h_keeps_the_rotor_within_its_bound_and_converges(tora, bound):
    r = run(tora, dataclasses.replace(LINEAR, hsat=(1.0 / bound,)))
    assert np.all(r.status == STATUS_OK)
    x = r.states
    # z1 -> 0 puts theta within the bound once the (z1, z2) loop's transient (c1 = 2.5 1/s)
    # is over; in that transient the rotor passes the quarter turn, which the saturated h
    # allows (there s'(h) ~ 0 and psi ~ 1)
    assert np.max(np.abs(x[:, 1])) > math.pi / 2
    assert np.max(np.abs(x[2000:, 1])) < bound + 0.02
    end = x[-1]
    assert np.all(np.abs(end[:2]) < 0.01) and np.all(np.abs(end[2:]) < 0.05), end
    # and the swing dies out no faster than the bounded reaction allows (plants/tora.py):
    # still over 0.2 m at 5 s
    assert np.max(np.abs(x[5000:6000, 0])) > 0.2


def converged(states, pos=0.01, vel=0.05):
    n = states.shape[1] // 2
    return bool(np.all(np.abs(states[-1, :n]) < pos) and np.all(np.abs(states[-1, n:]) < vel))


def test_the_shipped_tora_law_converges_from_the_books_condition_within_its_span(tora):
    plant, _ = tora
    _, gains = load_controller("tuned", plant)
    r = run(tora, gains, duration_s=plant.book_duration_s)
    assert np.all(r.status == STATUS_OK) and converged(r.states)
    # and not within the 10 s this project used to give it (the swing takes 12 s or more)
    assert not converged(r.states[:10001])


def test_the_shipped_vtol_law_converges_from_the_books_condition_because_its_h_is_bounded():
    plant = plants.get("vtol")
    kernel = load_kernel(plant)
    _, gains = load_controller("tuned", plant)
    final = getattr(gains, "final", gains)
    assert any(final.hsat_values(plant.n2))
    r = simulate(kernel, kernel.new_buffer(gains), plant.initial_state(), duration_s=10.0, rate_hz=1000.0)
    assert np.all(r.status == STATUS_OK) and converged(r.states)
    linear = dataclasses.replace(gains, hsat=())
    r = simulate(kernel, kernel.new_buffer(linear), plant.initial_state(), duration_s=10.0, rate_hz=1000.0)
    assert np.any(r.status != STATUS_OK)  # psi near-singular on the way
