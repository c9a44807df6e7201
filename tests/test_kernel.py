"""Behaviour of the compiled kernel at the edges: status codes, clamp, anti-windup, cache."""

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import plants
from rtctl.controller.gains import Gains
from rtctl.controller.kernel import load_kernel
from rtctl.controller.layout import STATUS_NON_FINITE, STATUS_OK, STATUS_PSI_SINGULAR


def cartpole():
    plant = plants.get("cartpole")
    kernel = load_kernel(plant)
    return plant, kernel


def test_non_finite_state_gives_status_and_zero_outputs():
    plant, k = cartpole()
    buf = k.new_buffer(Gains.book(plant), input_limit=(6.0,))
    buf[k.layout.slice("tau")] = 123.0
    for bad in (np.nan, np.inf):
        x = np.array([0.0, bad, 0.0, 0.0])
        status, out = k.evaluate(buf, x)
        assert status == STATUS_NON_FINITE
        assert np.all(out[k.layout.slice("tau")] == 0.0)
        assert np.all(out[k.layout.slice("u")] == 0.0)


def test_psi_bound_reports_singular_and_outputs_zero():
    plant, k = cartpole()
    buf = k.new_buffer(Gains.book(plant))
    buf[k.layout.offset("psi_min")] = 1e9  # nothing is that well conditioned
    status, out = k.evaluate(buf, np.array([0.0, 0.05, 0.0, 0.0]))
    assert status == STATUS_PSI_SINGULAR
    assert out[k.layout.slice("tau")][0] == 0.0


def test_clamp_and_anti_windup():
    plant, k = cartpole()
    L = k.layout
    buf = k.new_buffer(Gains.book(plant), input_limit=(6.0,))
    buf[L.offset("dt")] = 1e-3
    # far from equilibrium the law asks for far more than 6 N
    status, out = k.evaluate(buf, np.array([0.0, 0.1, 0.0, 0.0]), chi=np.array([0.2]))
    assert status == STATUS_OK
    assert abs(out[L.slice("tau_raw")][0]) > 6.0
    assert abs(out[L.slice("tau")][0]) == 6.0
    assert out[L.offset("saturated")] == 1.0
    assert out[L.slice("chi")][0] == 0.2  # frozen while saturated
    # near equilibrium: not saturated, chi advances by dt * z1
    status, out = k.evaluate(buf, np.array([1e-4, 0.0, 0.0, 0.0]), chi=np.array([0.2]))
    assert out[L.offset("saturated")] == 0.0
    z1 = out[L.slice("z1")][0]
    assert out[L.slice("chi")][0] == 0.2 + 1e-3 * z1


def test_set_point_shifts_only_z1():
    plant, k = cartpole()
    L = k.layout
    buf = k.new_buffer(Gains.book(plant), ref=(0.1,))
    status, out = k.evaluate(buf, np.array([0.1, 0.0, 0.0, 0.0]))
    assert status == STATUS_OK
    assert abs(out[L.slice("z1")][0]) < 1e-15 and abs(out[L.slice("tau")][0]) < 1e-12


def test_fast_entry_point_equals_dispatcher():
    plant, k = cartpole()
    buf = k.new_buffer(Gains.book(plant))
    buf[k.layout.slice("x")] = [0.01, 0.02, -0.03, 0.04]
    a, b = buf.copy(), buf.copy()
    assert k.fast_step()(a) == k.step(b)
    assert np.array_equal(a, b)


def test_cached_kernel_loads_in_a_new_process_without_sympy():
    load_kernel(plants.get("cartpole"))  # ensure it is on disk
    code = (
        "import sys, numpy as np, plants\n"
        "from rtctl.controller.kernel import load_kernel\n"
        "from rtctl.controller.gains import Gains\n"
        "p = plants.get('cartpole'); k = load_kernel(p)\n"
        "b = k.new_buffer(Gains.book(p)); b[k.layout.slice('x')] = [0, 0.01, 0, 0]\n"
        "print(k.step(b), 'sympy' in sys.modules, b[k.layout.slice('tau')][0])\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    status, sympy_loaded, tau = out.stdout.split()
    assert status == "0" and sympy_loaded == "False" and np.isfinite(float(tau))


def test_the_simulation_loops_come_from_their_template_without_its_placeholders():
    from rtctl.controller.templates import rollout_source

    source = rollout_source()
    assert "def batch_runs(" in source and "def simulate_zoh(" in source
    assert "placeholders begin" not in source and "step = rhs = rk4_step = None" not in source
    kernel = load_kernel(plants.get("cartpole"))
    # the generated module's own preamble values stand, not the template's placeholders
    assert kernel.module.BUF_PSI_DET == kernel.layout.offset("psi_det") != 0
    assert kernel.module.step is not None and kernel.module.rhs is not None


@pytest.mark.parametrize("name", ["chain_template.py", "lqr_template.py", "rollout_template.py"])
def test_every_template_is_a_module_and_reaches_the_kernels_without_its_placeholders(name):
    import importlib

    from rtctl.controller.templates import PLACEHOLDERS, TEMPLATE_FILES, template_body

    assert name in TEMPLATE_FILES
    importlib.import_module(f"rtctl.controller.{name[:-3]}")  # valid Python: linters and readers see code
    body = template_body(name)
    assert PLACEHOLDERS[0] not in body and PLACEHOLDERS[1] not in body
    kind = "lqr" if name == "lqr_template.py" else "backstepping"
    source = Path(load_kernel(plants.get("cartpole"), kind=kind).module.__file__).read_text()
    assert "# rtctl: placeholders" not in source
    first_def = body[body.index("@njit"):body.index("\n", body.index("def "))]
    assert first_def in source  # the template's own code is in the generated module


def test_a_template_without_its_placeholder_block_is_refused(tmp_path, monkeypatch):
    from rtctl.controller import templates

    (tmp_path / "broken.py").write_text("x = 1\n")
    monkeypatch.setattr(templates, "_HERE", tmp_path)
    with pytest.raises(RuntimeError, match="placeholder block"):
        templates.template_body("broken.py")
