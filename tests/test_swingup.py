"""The energy swing-up of the cart-pole: the law pumps energy, respects the clamp, and the
shipped design swings the model up from hanging and hands it to the chain, which holds it."""

from __future__ import annotations

import math
import subprocess
import sys

import numpy as np
import pytest

import plants
from plants.numeric import compiled_plant
from rtctl.controller.gains import TUNED_DIR
from rtctl.controller.swingup import SwingupGains, pendulum_vector, swing_up, swingup_force, wrap_angle
from rtctl.design.swingup import (SwingupSettings, chain_for, design_swingup, hanging_starts, load_swingup)

PLANT = plants.get("cartpole")
SHIPPED = TUNED_DIR / "cartpole-swingup.toml"


# the pendulum's inertia about its pivot and gravity moment, written out from each model's bodies
HAND_PENDULUM = {
    "cartpole": lambda P: (P["J"] + P["m"] * P["l"] ** 2, P["m"] * P["g"] * P["l"]),
    "furuta": lambda P: (P["J2"] + P["m2"] * P["l2"] ** 2, P["m2"] * P["g"] * P["l2"]),
}


@pytest.mark.parametrize("name", ["cartpole", "furuta"])
def test_the_plant_declares_its_pendulum_as_its_bodies_give_it(name):
    plant = plants.get(name)
    assert plant.pendulum_constants() == pytest.approx(HAND_PENDULUM[name](plant.params), rel=1e-12)
    with pytest.raises(ValueError, match="no swinging pendulum"):
        plants.get("vtol").pendulum_constants()


@pytest.mark.parametrize("name, box", [("cartpole", (0.4, 1.0)), ("furuta", (1.5, 3.0))])
def test_the_energy_term_alone_never_takes_energy_out_below_the_target(name, box):
    """Against the actuated coordinate held still (the input that gives it no acceleration),
    the law's input only adds energy to a pendulum below the target, whatever the coupling's
    sign (the cart's is + cos(theta), the Furuta arm's - cos(theta))."""
    plant = plants.get(name)
    cp = compiled_plant(plant)
    P = cp.params()
    inertia, moment = HAND_PENDULUM[name](plant.params)
    pendulum = pendulum_vector(plant)
    pump_only = SwingupGains(k_energy=30.0, accel_max=1e9, k_x=0.0, k_v=0.0, energy_target=0.0).vector()
    rng = np.random.default_rng(3)
    checked = 0
    for _ in range(2000):
        x = np.array([rng.uniform(-box[0], box[0]), rng.uniform(-math.pi, math.pi), rng.uniform(-box[1], box[1]),
                      rng.uniform(-3, 3)])
        energy = 0.5 * inertia * x[3] ** 2 + moment * (math.cos(x[1]) - 1.0)
        if energy >= 0.0:
            continue
        force = swingup_force(cp, P, x, pump_only, pendulum, 1e9)
        free, unit = cp.derivative(x, [0.0], P), cp.derivative(x, [1.0], P)
        still = -free[2] / (unit[2] - free[2])  # the input that leaves the cart (the arm) unaccelerated
        assert abs(cp.derivative(x, [still], P)[2]) < 1e-9
        pumped = inertia * x[3] * (cp.derivative(x, [force], P)[3] - cp.derivative(x, [still], P)[3])
        assert pumped >= -1e-9, x
        checked += 1
    assert checked > 1000


@pytest.mark.parametrize("name, limit", [("cartpole", 6.0), ("furuta", 1.0)])
def test_the_force_never_leaves_the_clamp(name, limit):
    plant = plants.get(name)
    cp = compiled_plant(plant)
    rng = np.random.default_rng(4)
    gains = SwingupGains(k_energy=300.0, accel_max=50.0).vector()
    P = cp.params()
    forces = [swingup_force(cp, P, rng.uniform(-5, 5, 4), gains, pendulum_vector(plant), limit) for _ in range(500)]
    assert max(abs(f) for f in forces) <= limit
    assert max(abs(f) for f in forces) == limit  # the strong gains do reach it


def test_wrap_angle_is_modulo_a_turn():
    assert wrap_angle(2 * math.pi + 0.1) == pytest.approx(0.1)
    assert wrap_angle(-2 * math.pi - 0.1) == pytest.approx(-0.1)
    assert abs(wrap_angle(math.pi)) == pytest.approx(math.pi)


def test_the_shipped_swingup_is_caught_from_every_hanging_start_as_its_certificate_says():
    import tomllib

    gains = load_swingup(str(SHIPPED))
    cert = tomllib.loads(SHIPPED.read_text())["swingup"]["certificate"]
    settings = SwingupSettings(travel_limit_m=cert["travel_limit_m"], force_limit_n=cert["force_limit_n"],
                               starts=cert["starts"], seed=cert["seed"])
    step, buf, layout = chain_for(PLANT, "tuned", settings.force_limit_n)
    for x0, catch_s in zip(hanging_starts(settings), cert["catch_s"]):
        run = swing_up(PLANT, gains, x0, chain_step=step, chain_buffer=buf, chain_layout=layout,
                       travel_limit_m=settings.travel_limit_m, force_limit_n=settings.force_limit_n)
        assert run.caught, (x0, run.peak_abs_x)
        assert run.caught_s == pytest.approx(catch_s, abs=2e-3)  # the figure in the file is this run's
        assert run.peak_abs_x <= settings.travel_limit_m and run.peak_abs_force <= settings.force_limit_n
        assert abs(wrap_angle(run.states[-1, 1])) < 0.05 and abs(run.states[-1, 0]) < 0.05
        assert np.max(np.abs(run.states[:, 1])) > math.pi  # it swung: started at pi and went beyond


def test_a_law_that_cannot_keep_the_cart_on_the_rail_is_not_caught():
    step, buf, layout = chain_for(PLANT, "tuned", 6.0)
    loose = SwingupGains(k_x=0.0, k_v=0.0, accel_max=5.0)  # nothing brings the cart back
    run = swing_up(PLANT, loose, np.array([0.0, math.pi, 0.0, 0.0]), chain_step=step, chain_buffer=buf,
                   chain_layout=layout, duration_s=12.0)
    assert not run.caught and run.peak_abs_x > 0.42


def test_the_search_never_returns_worse_than_its_start():
    step, buf, layout = chain_for(PLANT, "tuned", 6.0)
    settings = SwingupSettings(starts=2, duration_s=15.0)
    start = SwingupGains()
    design = design_swingup(PLANT, step, buf, layout, settings=settings, samples=3, polish=8, start=start)
    assert design.history == sorted(design.history, reverse=True)  # best so far only improves
    assert design.worst_catch_s <= design.history[0]
    assert design.evaluations == 1 + 3 + 8 or design.evaluations <= 1 + 3 + 8


@pytest.mark.heavy
def test_tune_swingup_writes_a_file_it_reads_back_and_a_figure(tmp_path):
    out = tmp_path / "swing.toml"
    proc = subprocess.run([sys.executable, "-m", "rtctl.cli", "tune", "cartpole", "--swingup", "--budget", "8",
                           "--no-plan", "--no-band", "--out", str(out)], capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr
    assert "worst catch" in proc.stdout and "rtctl tune --swingup:" in proc.stderr
    gains = load_swingup(str(out))
    assert gains.k_energy > 0
    assert (tmp_path / "swing.png").stat().st_size > 10_000
    import tomllib

    certificate = tomllib.loads(out.read_text())["swingup"]["certificate"]
    assert "x the minimum time from hanging at rest" in proc.stdout
    assert certificate["limit_infeasible_s"] < certificate["limit_feasible_s"] < 3.5  # the 6 N, 0.42 m bracket
    assert "plan" not in tomllib.loads(out.read_text())["swingup"]  # --no-plan: the energy law alone
    assert "catch" not in tomllib.loads(out.read_text())["swingup"]  # --no-band: the window alone


@pytest.mark.slow
def test_tune_swingup_adds_the_tracked_plan_the_runtime_reads(tmp_path):
    """The whole design as shipped (the plan's grid: about 2 min cold, seconds cached)."""
    from rtctl.controller.swingup import load_swing_track

    out = tmp_path / "swing.toml"
    proc = subprocess.run([sys.executable, "-m", "rtctl.cli", "tune", "cartpole", "--swingup", "--budget", "8",
                           "--out", str(out)], capture_output=True, text=True, timeout=1200)
    assert proc.returncode == 0, proc.stderr
    assert "tracking the plan" in proc.stdout and "check: 24/24" in proc.stdout
    track = load_swing_track(str(out))
    shipped = load_swing_track(str(SHIPPED))
    assert track is not None and np.array_equal(track.rows, shipped.rows)  # the shipped plan is what tune makes
    assert (tmp_path / "swing-plan.png").stat().st_size > 10_000
    from rtctl.controller.swingup import load_catch_band

    assert load_catch_band(str(out), "tuned") is not None  # and the chain's catch band
    assert "the swing-up and the catch" in proc.stdout


def test_the_shipped_certificate_states_the_limit_it_is_measured_against():
    import tomllib

    from rtctl.design.swingup_limit import swingup_min_time

    certificate = tomllib.loads(SHIPPED.read_text())["swingup"]["certificate"]
    limit = swingup_min_time(plants.get("cartpole"), force_limit_n=certificate["force_limit_n"],
                             travel_limit_m=certificate["travel_limit_m"])
    assert certificate["limit_feasible_s"] == limit.feasible_s
    assert certificate["limit_infeasible_s"] == limit.infeasible_s
    assert certificate["settled_over_limit"] == pytest.approx(max(certificate["settled_s"]) / limit.feasible_s)


def test_tune_swingup_says_why_for_another_plant_or_a_bad_file(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "rtctl.cli", "tune", "crane", "--swingup"],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode != 0 and "crane declares no swinging pendulum" in proc.stderr
    bad = tmp_path / "bad.toml"
    bad.write_text("[swingup]\nkind = 'energy'\nk_energy = 1.0\n")
    with pytest.raises(ValueError, match="lacks"):
        load_swingup(str(bad))


def test_a_model_without_grip_on_the_actuator_gives_no_input_not_a_wild_one():
    from rtctl.controller.swingup import swing_input

    gains = SwingupGains().vector()
    pendulum = pendulum_vector(PLANT)
    assert swing_input(0.0, 0.0, math.pi, 1.0, 0.0, 0.0, 0.1, gains, pendulum, 6.0) == 0.0  # per_input 0
    assert swing_input(0.0, 0.0, math.pi, 1.0, math.nan, 1.0, 0.1, gains, pendulum, 6.0) == 0.0
    assert abs(swing_input(0.0, 0.0, math.pi, 1.0, 0.0, 1.0, 0.1, gains, pendulum, 6.0)) > 0.0
