"""The generic law, for every plant and two gain sets: the compiled kernel equals the
sympy expressions, and along the true closed-loop flow the error variables obey

    dz1/dt = z2 - c1 z1 - lambda chi,     dz2/dt = -z1 - c2 z2,

checked by finite differences of the kernel's own z1, z2 along the plant's
vector field (the design's promise, independent of how it was derived).
"""

import numpy as np
import pytest
import sympy as sp

import plants
from plants.numeric import compiled_plant
from rtctl.controller.backstepping import derive_law
from rtctl.controller.gains import Gains
from rtctl.controller.kernel import load_kernel
from rtctl.controller.layout import STATUS_OK

from .helpers import rel_err

ACCEPTED = 100


def gain_sets(plant):
    book = Gains.book(plant)
    K = np.array(book.K1)
    other = Gains(K1=tuple(map(tuple, 1.3 * K + 0.1)), K2=tuple(map(tuple, 0.6 * K - 0.05)),
                  c1=2.0, c2=3.0, lam=0.5, source="test")
    # the generalised output: the actuated error saturated in z1 (widths 0.5 and 2)
    saturated = Gains(K1=other.K1, K2=other.K2, c1=2.0, c2=3.0, lam=0.5, source="test",
                      sat=tuple([2.0, 0.5][:plant.n2]))
    # and h = K1 q1 + K2 (p1 - g p2) saturated too (bounds 0.8 and 4)
    bounded = Gains(K1=other.K1, K2=other.K2, c1=2.0, c2=3.0, lam=0.5, source="test",
                    sat=tuple([2.0, 0.5][:plant.n2]), hsat=tuple([1.25, 0.25][:plant.n2]))
    # and z1 weighted in V: z2' = -gamma z1 - c2 z2 (the book: gamma = 1)
    coupled = Gains(K1=other.K1, K2=other.K2, c1=2.0, c2=3.0, lam=0.5, source="test",
                    sat=tuple([2.0, 0.5][:plant.n2]), gamma=6.0)
    return {"book": book, "other": other, "saturated": saturated, "bounded": bounded, "coupled": coupled}


CASES = [(name, which) for name in plants.NAMES for which in ("book", "other", "saturated", "bounded", "coupled")]


@pytest.fixture(scope="module")
def kernels():
    return {}


def setup(name, which, kernels):
    if name not in kernels:
        kernels[name] = load_kernel(plants.get(name))
    kernel = kernels[name]
    plant = kernel.plant
    gains = gain_sets(plant)[which]
    buf = kernel.new_buffer(gains)  # no clamp: the law itself
    buf[kernel.layout.offset("dt")] = 0.0
    return kernel, plant, gains, buf


def good_states(kernel, buf, rng, count):
    """Random (x, chi) where psi is well conditioned (|det| >= 10% of nominal)."""
    L = kernel.layout
    nominal = buf[L.offset("psi_min")] / 0.01
    found, tries = [], 0
    while len(found) < count and tries < 20 * count:
        tries += 1
        x = rng.normal(0.0, 0.2, 2 * L.n)
        chi = rng.normal(0.0, 0.1, L.n2)
        status, out = kernel.evaluate(buf, x, chi)
        if status == STATUS_OK and abs(out[L.offset("psi_det")]) >= 0.1 * nominal:
            found.append((x, chi))
    assert len(found) >= count, f"only {len(found)} well-conditioned states in {tries} tries"
    return found


@pytest.mark.parametrize("name,which", CASES)
def test_error_dynamics_along_the_flow(name, which, kernels):
    kernel, plant, gains, buf = setup(name, which, kernels)
    L = kernel.layout
    cp = compiled_plant(plant)
    P = cp.params()
    rng = np.random.default_rng(3)

    probe = buf.copy()
    probe[L.offset("psi_min")] = 0.0  # only z1, z2 are read at the nearby points

    def zs(x, chi):
        status, out = kernel.evaluate(probe, x, chi)
        assert status == STATUS_OK
        return out[L.slice("z1")].copy(), out[L.slice("z2")].copy()

    for x, chi in good_states(kernel, buf, rng, ACCEPTED):
        _, out = kernel.evaluate(buf, x, chi)
        tau = out[L.slice("tau")].copy()
        z1, z2 = out[L.slice("z1")].copy(), out[L.slice("z2")].copy()
        xdot = cp.derivative(x, tau, P)
        chidot = z1
        h = 1e-4 / max(1.0, float(np.max(np.abs(xdot))))  # a step small against the motion
        # fourth-order central difference of z(x + s xdot, chi + s chidot) at s = 0
        samples = {s: zs(x + s * h * xdot, chi + s * h * chidot) for s in (-2, -1, 1, 2)}
        dz1 = (8 * (samples[1][0] - samples[-1][0]) - (samples[2][0] - samples[-2][0])) / (12 * h)
        dz2 = (8 * (samples[1][1] - samples[-1][1]) - (samples[2][1] - samples[-2][1])) / (12 * h)
        assert rel_err(dz1, z2 - gains.c1 * z1 - gains.lam * chi) <= 1e-6
        assert rel_err(dz2, -gains.gamma * z1 - gains.c2 * z2) <= 1e-6


@pytest.mark.parametrize("name,which", CASES)
def test_kernel_equals_sympy(name, which, kernels):
    kernel, plant, gains, buf = setup(name, which, kernels)
    L = kernel.layout
    law = derive_law(plant)
    s = law.symbols
    numeric = {s.params[k]: v for k, v in zip(plant.params, kernel.params)}
    gain_values = {}
    for Ksym, Kval in ((s.K1, gains.K1), (s.K2, gains.K2)):
        for i in range(plant.n2):
            for j in range(plant.n1):
                gain_values[Ksym[i, j]] = Kval[i][j]
    gain_values.update({s.c1: gains.c1, s.c2: gains.c2, s.lam: gains.lam, s.gam: gains.gamma})
    gain_values.update(dict(zip(s.sat, gains.sat_values(plant.n2))))
    gain_values.update(dict(zip(s.hsat, gains.hsat_values(plant.n2))))
    args = list(s.q) + list(s.p) + list(s.chi) + list(s.ref)
    fixed = {**numeric, **gain_values}
    exprs = [m.xreplace(fixed) for m in (law.z1, law.z2, law.psi, law.rhs, law.input_offset, law.input_gain)]
    f = sp.lambdify(args, exprs, "numpy")
    rng = np.random.default_rng(4)
    for x, chi in good_states(kernel, buf, rng, 30):
        ref = rng.normal(0.0, 0.1, plant.n2)
        buf[L.slice("ref")] = ref
        z1, z2, psi, rhs, off, gain = (np.asarray(v, dtype=float) for v in f(*x, *chi, *ref))
        u = np.linalg.solve(psi, rhs.reshape(-1))
        tau = off.reshape(-1) + gain @ u
        status, out = kernel.evaluate(buf, x, chi)
        assert status == STATUS_OK
        assert rel_err(out[L.slice("z1")], z1.reshape(-1)) <= 1e-10
        assert rel_err(out[L.slice("z2")], z2.reshape(-1)) <= 1e-10
        assert rel_err(out[L.slice("u")], u) <= 1e-10
        assert rel_err(out[L.slice("tau_raw")], tau) <= 1e-10
        assert rel_err(out[L.offset("psi_det")], np.linalg.det(psi)) <= 1e-10
