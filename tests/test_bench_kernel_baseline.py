"""`rtctl bench kernel` compares the compiled law with a sympy-lambdify baseline of the same
law; the baseline must read every gain slot the kernel reads (it once missed the saturations
and the command stopped with a NameError), and compute the same input."""

import numpy as np
import pytest

import plants
from rtctl.bench import bench_plant, lambdify_law
from rtctl.controller.gains import Gains
from rtctl.controller.kernel import load_kernel


@pytest.mark.parametrize("name", ["cartpole", "vtol"])
def test_the_baseline_computes_the_kernels_input_with_both_saturations(name):
    plant = plants.get(name)
    kernel = load_kernel(plant)
    book = Gains.book(plant)
    gains = Gains(K1=book.K1, K2=book.K2, c1=2.0, c2=3.0, lam=0.5, sat=(2.0,) * plant.n2, hsat=(1.5,) * plant.n2)
    buf = kernel.new_buffer(gains)
    L = kernel.layout
    buf[L.offset("dt")] = 0.0
    buf[L.slice("x")] = np.random.default_rng(1).normal(0.0, 0.05, 2 * plant.n)
    kernel.step(buf)
    np.testing.assert_allclose(lambdify_law(kernel)(buf), buf[L.slice("tau_raw")], rtol=1e-9, atol=1e-12)


def test_bench_plant_prints_a_ratio_to_its_baseline():
    row = bench_plant("cartpole", calls=200, repeats=1, baseline_calls=20)
    assert row["kernel_ns"] > 0 and row["lambdify_ns"] > 0
    assert row["speedup_vs_lambdify"] == pytest.approx(row["lambdify_ns"] / row["kernel_ns"])
