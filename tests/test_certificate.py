"""Every region figure of a certificate is a closed-loop run, and the limit counts what a
controller's own run witnesses."""

import numpy as np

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
