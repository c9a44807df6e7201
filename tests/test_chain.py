"""Sequential composition: a chain of laws in one kernel, switched inside ``step``."""

from dataclasses import replace

import numpy as np
import pytest

import plants
from rtctl.controller.gains import ChainGains, Gains, GainsError, Stage, load_controller, write_controller_file
from rtctl.controller.kernel import load_kernel
from rtctl.controller.layout import STATUS_NON_FINITE, STATUS_OK

# the outer law's h is bounded (hsat), the final's is not, and the final weighs z1 (gamma):
# a switch must carry both saturations and the coupling
OUTER = Gains(K1=((4.0,),), K2=((0.8,),), c1=3.0, c2=6.0, lam=0.0, hsat=(1.0,))
FINAL = Gains(K1=((2.2,),), K2=((0.5,),), c1=3.4, c2=5.4, lam=0.2, sat=(0.5,), gamma=4.0)
P = tuple(tuple(float(v) for v in row) for row in np.diag([1.0, 4.0, 0.25, 0.25]))


def chain(rho=0.01, hysteresis=1.5):
    return ChainGains(stages=(Stage(OUTER, float("inf"), P), Stage(FINAL, rho, P)), hysteresis=hysteresis)


def step_at(kernel, buf, x, chi=None):
    L = kernel.layout
    buf[L.slice("x")] = x
    if chi is not None:
        buf[L.slice("chi")] = chi
    status = kernel.step(buf)
    return status, buf[L.slice("tau_raw")][0], int(buf[L.offset("active")])


def alone(kernel, gains, x, chi=0.0):
    status, out = kernel.evaluate(kernel.new_buffer(gains), np.asarray(x, dtype=float), np.array([chi]))
    return out[kernel.layout.slice("tau_raw")][0]


def test_the_stage_in_control_is_the_last_whose_region_holds_the_state():
    plant = plants.get("cartpole")
    kernel = load_kernel(plant)
    buf = kernel.new_buffer(chain())
    near = np.array([0.01, 0.02, 0.0, 0.0])   # V = 1e-4 + 1.6e-3 < 0.01
    far = np.array([0.0, 0.2, 0.0, 0.0])      # V = 0.16
    status, tau, active = step_at(kernel, buf, far)
    assert status == STATUS_OK and active == 0
    assert tau == pytest.approx(alone(kernel, OUTER, far), rel=1e-12)
    assert tau != pytest.approx(alone(kernel, replace(OUTER, hsat=()), far), rel=1e-3)  # the bound matters here
    status, tau, active = step_at(kernel, buf, near, chi=[0.3])  # chi restarts at the switch
    assert status == STATUS_OK and active == 1
    assert tau == pytest.approx(alone(kernel, FINAL, near), rel=1e-12)
    assert tau != pytest.approx(alone(kernel, replace(FINAL, gamma=1.0), near), rel=1e-3)  # gamma matters here
    assert buf[kernel.layout.offset("psi_min")] > 0
    status, tau, active = step_at(kernel, buf, far)  # and back: the outer law's own coupling (1)
    assert active == 0 and tau == pytest.approx(alone(kernel, OUTER, far), rel=1e-12)


def test_hysteresis_keeps_the_stage_on_its_regions_edge():
    plant = plants.get("cartpole")
    kernel = load_kernel(plant)
    buf = kernel.new_buffer(chain(rho=0.01, hysteresis=1.5))
    assert step_at(kernel, buf, np.array([0.0, 0.04, 0.0, 0.0]))[2] == 1      # V = 0.0064
    assert step_at(kernel, buf, np.array([0.0, 0.06, 0.0, 0.0]))[2] == 1      # V = 0.0144 <= 1.5 rho
    assert step_at(kernel, buf, np.array([0.0, 0.07, 0.0, 0.0]))[2] == 0      # V = 0.0196 > 1.5 rho
    assert step_at(kernel, buf, np.array([0.0, 0.06, 0.0, 0.0]))[2] == 0      # back in only below rho


def test_the_region_is_relative_to_the_set_point():
    plant = plants.get("cartpole")
    kernel = load_kernel(plant)
    buf = kernel.new_buffer(chain(), ref=(0.3,))
    assert step_at(kernel, buf, np.array([0.3, 0.0, 0.0, 0.0]))[2] == 1
    assert step_at(kernel, buf, np.array([0.0, 0.0, 0.0, 0.0]))[2] == 0


def test_a_non_finite_state_is_a_status_not_a_crash():
    plant = plants.get("cartpole")
    kernel = load_kernel(plant)
    buf = kernel.new_buffer(chain())
    status, _, _ = step_at(kernel, buf, np.array([0.0, np.nan, 0.0, 0.0]))
    assert status == STATUS_NON_FINITE
    assert buf[kernel.layout.slice("tau")][0] == 0.0


def test_a_chain_file_loads_as_the_runtime_loads_a_controller(tmp_path):
    plant = plants.get("cartpole")
    path = tmp_path / "chain.toml"
    write_controller_file(path, plant, "backstepping", chain(), {"note": "test"})
    assert '[controller]\nkind = "chain"' in path.read_text()
    kind, gains = load_controller(str(path), plant)
    assert kind == "backstepping" and isinstance(gains, ChainGains)   # the runtime's load_kernel(kind) serves it
    assert gains.stages[1].gains.sat == (0.5,) and gains.stages[1].rho == 0.01 and gains.hysteresis == 1.5
    assert gains.stages[0].gains.hsat == (1.0,) and gains.stages[1].gains.hsat == ()
    kernel = load_kernel(plant, kind=kind)
    buf = kernel.new_buffer(gains, input_limit=(6.0,))
    buf[kernel.layout.slice("x")] = [0.0, 0.2, 0.0, 0.0]
    assert kernel.fast_step()(buf) == STATUS_OK and abs(buf[kernel.layout.slice("tau")][0]) <= 6.0
    good = path.read_text()
    path.write_text(good.replace("hysteresis = 1.5", "hysteresis = 0.5"))
    with pytest.raises(GainsError, match="hysteresis"):
        load_controller(str(path), plant)
    path.write_text(good.replace("hsat = [\n    1.0,\n]", "hsat = [\n    -1.0,\n]"))
    with pytest.raises(GainsError, match=r"stage 1: hsat must be one finite value >= 0 \(one per actuated coordinate of cartpole\), got \[-1.0\]"):
        load_controller(str(path), plant)


def test_a_chain_runs_in_the_loops_compiled_decision():
    """The loop's cycle decision calls the kernel's step: a chain needs nothing of it."""
    from rtctl.runtime.cycle_decision import load_decision_module

    plant = plants.get("cartpole")
    kernel = load_kernel(plant)
    module = load_decision_module(kernel)
    assert module.kernel_step is kernel.module.step  # the chain switch is inside it
