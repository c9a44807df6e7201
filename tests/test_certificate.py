"""Every region figure of a certificate is a closed-loop run, and the limit counts what a
controller's own run witnesses."""

import numpy as np
import pytest

import plants
from rtctl.design.certificate import Grid2D, regions_2d
from rtctl.design.limit import LimitGrid
from rtctl.sim.region import exact_scenario
from rtctl.controller.gains import load_controller
from rtctl.controller.kernel import load_kernel
from rtctl.sim.rollout import simulate

GRID = Grid2D(1, np.linspace(-0.3, 0.3, 5), np.linspace(-1.5, 1.5, 5))


def converged(run, scenario) -> bool:
    """Judged from the log alone: never outside the bounds, within tolerance from some step on."""
    states = run.states
    if len(states) < int(round(scenario.duration_s * scenario.rate_hz)) or np.any(np.abs(states) > scenario.state_bound):
        return False
    inside = np.all(np.abs(states) <= scenario.tol, axis=1)
    return bool(inside[-1])


@pytest.mark.heavy
def test_the_2d_region_is_what_independent_runs_find():
    plant = plants.get("cartpole")
    kind, gains = load_controller("tuned-lqr", plant)
    scenario = exact_scenario(plant, 4.0)
    r = regions_2d(plant, kind, gains, [scenario], plant.input_limit, GRID)
    grid = r["_maps"]["exact"]
    kernel = load_kernel(plant, kind=kind)
    buf = kernel.new_buffer(gains, input_limit=plant.input_limit)
    for (i, j), x0 in zip(np.ndindex(grid.shape), GRID.states(plant.n)):
        run = simulate(kernel, buf, x0, duration_s=scenario.duration_s, rate_hz=scenario.rate_hz,
                       internal_hz=scenario.internal_hz)
        assert grid[i, j] == converged(run, scenario), x0
    assert 0 < grid.mean() < 1  # the grid crosses the region's edge
    assert r["exact"]["share"] == grid.mean()


def test_points_a_controller_recovers_count_in_the_limit():
    plant = plants.get("cartpole")
    kind, gains = load_controller("tuned-lqr", plant)
    none = LimitGrid(GRID.q_values, GRID.p_values, np.zeros((5, 5), dtype=bool), 0, 0, "nothing found")
    r = regions_2d(plant, kind, gains, [exact_scenario(plant, 4.0)], plant.input_limit, GRID, none)
    e = r["exact"]
    assert e["limit_missed_points"] == round(25 * e["share"]) > 0
    assert e["limit_share"] == e["share"] and e["ratio_to_limit"] == 1.0


@pytest.mark.heavy
def test_the_offset_and_centre_about_the_probe_and_the_wander_at_rest_are_what_independent_runs_find():
    """The median offset at 10 s over the probes about the book's condition, where the cart is
    centred at 10 s (|its mean over 6.7-13.3 s|, the median and range over the probes), and the
    cart's wander at rest (the median over the rest starts of the largest |x| over the second
    half), against the logs of runs of the reference simulator."""
    from rtctl.design.certificate import REST_S, performance, probes_about, rest_starts
    from rtctl.sim.region import digital_scenario, scenario_for

    plant = plants.get("cartpole")
    kind, gains = load_controller("tuned-lqr", plant)
    scenario = scenario_for(plant, digital_scenario(plant), gains.accel_noise)
    perf = performance(plant, kind, gains, scenario, plant.input_limit)
    kernel = load_kernel(plant, kind=kind)
    buf = kernel.new_buffer(gains, input_limit=plant.input_limit)

    def run(x0, duration):
        return simulate(kernel, buf, x0, duration_s=duration, rate_hz=scenario.rate_hz,
                        internal_hz=scenario.internal_hz, delay_steps=scenario.delay_steps,
                        estimator=scenario.estimator, estimator_start=scenario.estimator_start).states

    probes = probes_about(plant, np.array([0.0, 0.1, 0.0, 0.0]))
    assert len(probes) == 15 and np.allclose(probes[7], [0.0, 0.1, 0.0, 0.0])
    offsets = [abs(run(x0, 10.0)[-1, 0]) for x0 in probes]
    assert perf["x_offset_at_10_s_median"] == pytest.approx(np.median(offsets), rel=1e-6, abs=1e-9)
    assert perf["x_offset_at_10_s"] == pytest.approx(offsets[7], rel=1e-6, abs=1e-9)
    steps = int(round(40.0 / 3.0 * scenario.rate_hz))  # the window 6.7-13.3 s, centred on 10 s
    centres = [abs(np.mean(run(x0, 40.0 / 3.0)[steps // 2:steps, 0])) for x0 in probes]
    assert perf["x_centre_at_10_s"] == pytest.approx(np.median(centres), rel=1e-6, abs=1e-9)
    assert perf["x_centre_at_10_s_range"] == pytest.approx([min(centres), max(centres)], rel=1e-6, abs=1e-9)
    # the centre is not the sample at 10 s: most probes are, at 10 s, away from the centre of their cycle
    assert np.median(np.abs(np.array(offsets) - np.array(centres))) > 2 * 1.0 / 51200
    wander = []
    for x0 in rest_starts(plant, scenario):
        states = run(x0, REST_S)
        wander.append(np.max(np.abs(states[len(states) // 2:, 0])))
    assert perf["x_wander_at_rest"] == pytest.approx(np.median(wander), rel=1e-3)
    assert perf["x_wander_at_rest_range"] == pytest.approx([min(wander), max(wander)], rel=1e-3)


def test_every_shipped_controller_states_the_input_limit_it_was_designed_under():
    """The plant's declared limit (its clamp), or "none" for the book's unlimited inputs."""
    import tomllib

    from rtctl.controller.gains import TUNED_DIR

    files = [p for p in sorted(TUNED_DIR.glob("*.toml")) if not p.name.endswith("-swingup.toml")]
    assert len(files) == 16  # the law and the LQR peer of each of the eight plants shipped
    for path in files:
        doc = tomllib.loads(path.read_text())
        plant = plants.get(doc["controller"]["plant"])
        stated = doc["certificate"]["input_limit"]
        assert stated == (list(plant.input_limit) if plant.input_limit else "none"), path.name
