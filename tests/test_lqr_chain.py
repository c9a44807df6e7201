"""A chain of LQRs in the LQR kernel, switched inside ``step`` as a chain of laws is: the
peer given the law's structure."""

import math

import numpy as np
import pytest

import plants
from rtctl.controller.gains import (GainsError, LqrChainGains, LqrGains, LqrStage, load_controller,
                                    write_controller_file)
from rtctl.controller.kernel import load_kernel
from rtctl.controller.layout import STATUS_NON_FINITE, STATUS_OK
from rtctl.controller.lqr import design_lqr

PLANT = plants.get("cartpole")
P = tuple(tuple(float(v) for v in row) for row in np.diag([1.0, 4.0, 0.25, 0.25]))
ZERO = tuple(tuple(0.0 for _ in range(4)) for _ in range(4))
OUTER = design_lqr(PLANT, rho=0.1, input_limit=PLANT.input_limit)
FINAL = design_lqr(PLANT, rho=10.0, input_limit=PLANT.input_limit)


def chain(rho=0.01, hysteresis=1.5) -> LqrChainGains:
    return LqrChainGains(stages=(LqrStage(OUTER, math.inf, ZERO), LqrStage(FINAL, rho, P)), hysteresis=hysteresis)


def step_at(kernel, buf, x):
    L = kernel.layout
    buf[L.slice("x")] = x
    status = kernel.step(buf)
    return status, buf[L.slice("tau_raw")][0], int(buf[L.offset("active")])


def alone(kernel, gains: LqrGains, x) -> float:
    buf = kernel.new_buffer(gains)
    return step_at(kernel, buf, x)[1]


def test_the_lqr_in_control_is_the_last_whose_region_holds_the_state_with_hysteresis():
    kernel = load_kernel(PLANT, kind="lqr")
    buf = kernel.new_buffer(chain())
    far, near, edge = [0.0, 0.2, 0.0, 0.0], [0.01, 0.02, 0.0, 0.0], [0.0, 0.06, 0.0, 0.0]  # V: 0.16, 0.0017, 0.0144
    status, tau, active = step_at(kernel, buf, far)
    assert status == STATUS_OK and active == 0 and tau == pytest.approx(alone(kernel, OUTER, far), rel=1e-12)
    status, tau, active = step_at(kernel, buf, near)
    assert active == 1 and tau == pytest.approx(alone(kernel, FINAL, near), rel=1e-12)
    assert alone(kernel, FINAL, near) != pytest.approx(alone(kernel, OUTER, near), rel=1e-3)  # the switch shows
    assert step_at(kernel, buf, edge)[2] == 1    # V <= 1.5 rho: kept
    assert step_at(kernel, buf, far)[2] == 0
    assert step_at(kernel, buf, edge)[2] == 0    # back in only below rho
    single = kernel.new_buffer(FINAL)
    assert step_at(kernel, single, far)[2] == -1  # one LQR: no switch at all


def test_the_region_is_relative_to_the_set_point_and_a_non_finite_state_is_a_status():
    kernel = load_kernel(PLANT, kind="lqr")
    buf = kernel.new_buffer(chain(), ref=(0.3,))
    assert step_at(kernel, buf, [0.3, 0.0, 0.0, 0.0])[2] == 1
    assert step_at(kernel, buf, [0.0, 0.0, 0.0, 0.0])[2] == 0
    status, _, _ = step_at(kernel, buf, [0.0, np.nan, 0.0, 0.0])
    assert status == STATUS_NON_FINITE and buf[kernel.layout.slice("tau")][0] == 0.0


def test_an_lqr_chain_file_round_trips_and_names_its_errors(tmp_path):
    path = tmp_path / "peer.toml"
    write_controller_file(path, PLANT, "lqr", chain(), {"note": "test"})
    assert '[controller]\nkind = "lqr-chain"' in path.read_text()
    kind, gains = load_controller(str(path), PLANT)
    assert kind == "lqr" and isinstance(gains, LqrChainGains)  # the LQR kernel serves it
    assert gains.K == FINAL.K and gains.stages[0].gains.K == OUTER.K and gains.stages[1].rho == 0.01
    assert gains.hysteresis == 1.5
    kernel = load_kernel(PLANT, kind=kind)
    buf = kernel.new_buffer(gains, input_limit=(6.0,))
    buf[kernel.layout.slice("x")] = [0.0, 0.2, 0.0, 0.0]
    assert kernel.fast_step()(buf) == STATUS_OK and abs(buf[kernel.layout.slice("tau")][0]) == 6.0
    good = path.read_text()
    path.write_text(good.replace("hysteresis = 1.5", "hysteresis = 0.5"))
    with pytest.raises(GainsError, match="hysteresis"):
        load_controller(str(path), PLANT)
    path.write_text(good.replace("rho = 0.01", "rho = -1.0"))
    with pytest.raises(GainsError, match="stage 2: rho must be > 0"):
        load_controller(str(path), PLANT)
    path.write_text(good.replace("[[stage]]\nK = ", "[[stage]]\nKK = ", 1))
    with pytest.raises(GainsError, match=r"stage 1: unknown key 'KK' \(known: K, P, rho\)"):
        load_controller(str(path), PLANT)


def test_a_chain_of_lqrs_is_run_by_the_simulation_loops():
    """From far out the outer LQR acts, near rest the final one: the batch runs see the
    chain as the runtime does, through the kernel's step."""
    from rtctl.sim.rollout import simulate

    kernel = load_kernel(PLANT, kind="lqr")
    buf = kernel.new_buffer(chain(rho=0.02), input_limit=(6.0,))
    run = simulate(kernel, buf, np.array([0.0, 0.15, 0.0, 0.0]), duration_s=6.0, rate_hz=1000.0)
    assert np.all(np.abs(run.states[-1]) < 0.01)
    tau = run.tau[:, 0]
    outer = simulate(kernel, kernel.new_buffer(OUTER, input_limit=(6.0,)), np.array([0.0, 0.15, 0.0, 0.0]),
                     duration_s=6.0, rate_hz=1000.0).tau[:, 0]
    assert tau[0] == pytest.approx(outer[0], rel=1e-12)      # the start: the outer LQR
    assert not np.allclose(tau[-2000:], outer[-2000:])       # then another
