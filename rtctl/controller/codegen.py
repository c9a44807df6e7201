"""Generate the control kernel's Numba source from the law's sympy expressions.

The generated module holds:

- ``_law(buf) -> status``: one control step of the law over the packed buffer of
  :mod:`rtctl.controller.layout` (reads state, chi, set point, gains, saturation; writes u, the
  physical input before and after the clamp, z1, z2, det psi; advances chi unless the
  input saturated). Plant parameters are baked in as constants (they are part of the
  cache key), gains are read from the buffer (the tuner varies them without
  recompiling). It never allocates and never raises: a non-finite result or
  ``|det psi| < psi_min`` zeroes the outputs and comes back as a status code.
- ``step(buf) -> status``: ``_law`` behind the chain's switch (when the buffer holds a
  chain: the stage in control chosen by its region, its gains copied into the law's
  slots), the kernel contract of docs/architecture.md for one law or a chain alike;
- the closed-loop simulation loops of :mod:`rtctl.sim.rollout`, compiled against
  this ``step`` and the plant's ``rhs``.
"""

from __future__ import annotations

import sympy as sp

from plants import codegen as emit
from plants.base import Plant
from plants.numeric import plant_module_name

from .backstepping import LawExpressions
from .layout import STATUS_NON_FINITE, STATUS_OK, STATUS_PSI_SINGULAR, KernelLayout
from .rollout_loops import log_columns, rollout_source


def _solve_lines(n2: int, indent: str) -> list[str]:
    """Cramer's rule for psi u = r, printed for the size n2 (det already computed)."""
    P = sp.Matrix(n2, n2, lambda i, j: sp.Symbol(f"psi{i}{j}"))
    r = sp.Matrix([sp.Symbol(f"r{i}") for i in range(n2)])
    adj_r = (P.adjugate() * r) if n2 > 1 else r
    return [f"{indent}u{i} = ({sp.pycode(adj_r[i])}) * inv_det" for i in range(n2)]


def _det_expr(n2: int) -> str:
    P = sp.Matrix(n2, n2, lambda i, j: sp.Symbol(f"psi{i}{j}"))
    return sp.pycode(P.det(method="berkowitz").expand())


def _actuated_ref(plant: Plant) -> list[int]:
    actuated = list(plant.actuated_index)
    return [actuated.index(i) if i in actuated else -1 for i in range(2 * plant.n)]


def kernel_source(plant: Plant, law: LawExpressions, params: list[float]) -> str:
    """The full source of the generated kernel module for ``plant`` with ``params``."""
    n, n1, n2, m = plant.n, plant.n1, plant.n2, len(plant.input_names)
    L = KernelLayout(n=n, n1=n1, n2=n2, m=m)
    s = law.symbols
    numeric = {s.params[name]: sp.Float(value, 17) for name, value in zip(plant.params, params)}

    names: dict[sp.Symbol, str] = {}
    ox, ochi, oref = L.offset("x"), L.offset("chi"), L.offset("ref")
    for i in range(n):
        names[s.q[i]] = f"buf[{ox + i}]"
        names[s.p[i]] = f"buf[{ox + n + i}]"
    for i in range(n2):
        names[s.chi[i]] = f"buf[{ochi + i}]"
        names[s.ref[i]] = f"buf[{oref + i}]"
    for key, K in (("K1", s.K1), ("K2", s.K2)):
        base = L.offset(key)
        for i in range(n2):
            for j in range(n1):
                if isinstance(K[i, j], sp.Symbol):
                    names[K[i, j]] = f"buf[{base + i * n1 + j}]"
    for sym, key in ((s.c1, "c1"), (s.c2, "c2"), (s.lam, "lam")):
        names[sym] = f"buf[{L.offset(key)}]"
    for i in range(n2):
        names[s.sat[i]] = f"buf[{L.offset('sat') + i}]"

    targets: list[tuple[str, sp.Expr]] = []
    targets += [(f"z1_{i}", law.z1[i]) for i in range(n2)]
    targets += [(f"z2_{i}", law.z2[i]) for i in range(n2)]
    targets += [(f"psi{i}{j}", law.psi[i, j]) for i in range(n2) for j in range(n2)]
    targets += [(f"r{i}", law.rhs[i]) for i in range(n2)]
    targets += [(f"off{j}", law.input_offset[j]) for j in range(m)]
    targets += [(f"gain{j}{k}", law.input_gain[j, k]) for j in range(m) for k in range(n2)]
    targets = [(t, e.xreplace(numeric)) for t, e in targets]
    body = emit.emit_assignments(targets, names)

    o = {name: L.offset(name) for name in ("dt", "tau_max", "psi_min", "u", "tau", "tau_raw", "z1", "z2", "psi_det", "saturated")}
    ind = "    "
    tail: list[str] = [f"{ind}det = {_det_expr(n2)}", f"{ind}buf[{o['psi_det']}] = det"]
    finite_checks = " and ".join(
        [f"math.isfinite({v})" for v in ["det"] + [f"z1_{i}" for i in range(n2)] + [f"z2_{i}" for i in range(n2)]]
    )
    tail += [
        f"{ind}if not ({finite_checks}):",
        f"{ind}    _zero_outputs(buf)",
        f"{ind}    return {STATUS_NON_FINITE}",
    ]
    tail += [f"{ind}buf[{o['z1'] + i}] = z1_{i}" for i in range(n2)]
    tail += [f"{ind}buf[{o['z2'] + i}] = z2_{i}" for i in range(n2)]
    tail += [
        f"{ind}if abs(det) < buf[{o['psi_min']}]:",
        f"{ind}    _zero_outputs(buf)",
        f"{ind}    return {STATUS_PSI_SINGULAR}",
        f"{ind}inv_det = 1.0 / det",
    ]
    tail += _solve_lines(n2, ind)
    tail.append(f"{ind}saturated = False")
    for j in range(m):
        raw = " + ".join([f"off{j}"] + [f"gain{j}{k} * u{k}" for k in range(n2)])
        tail += [
            f"{ind}raw{j} = {raw}",
            f"{ind}lim{j} = buf[{o['tau_max'] + j}]",
            f"{ind}applied{j} = min(max(raw{j}, -lim{j}), lim{j})",
            f"{ind}if applied{j} != raw{j}:",
            f"{ind}    saturated = True",
        ]
    checks = " and ".join([f"math.isfinite(u{i})" for i in range(n2)] + [f"math.isfinite(raw{j})" for j in range(m)])
    tail += [
        f"{ind}if not ({checks}):",
        f"{ind}    _zero_outputs(buf)",
        f"{ind}    return {STATUS_NON_FINITE}",
    ]
    tail += [f"{ind}buf[{o['u'] + i}] = u{i}" for i in range(n2)]
    for j in range(m):
        tail += [f"{ind}buf[{o['tau_raw'] + j}] = raw{j}", f"{ind}buf[{o['tau'] + j}] = applied{j}"]
    tail += [
        f"{ind}buf[{o['saturated']}] = 1.0 if saturated else 0.0",
        f"{ind}dt = buf[{o['dt']}]",
        f"{ind}if dt > 0.0 and not saturated:",
    ]
    tail += [f"{ind}    buf[{ochi + i}] += dt * z1_{i}" for i in range(n2)]
    tail.append(f"{ind}return {STATUS_OK}")

    zero_fields = [("u", n2), ("tau", m), ("tau_raw", m)]
    zero_lines = [f"    buf[{L.offset(f) + i}] = 0.0" for f, size in zero_fields for i in range(size)]
    cols = log_columns(L)
    header = [
        f'"""Generated by rtctl.controller.codegen: block backstepping kernel for {plant.name!r}. Do not edit."""',
        "import math",
        "import numpy as np",
        "from numba import njit, prange",
        f"from {plant_module_name(plant)} import rhs, rk4_step",
        "",
        f"N = {n}",
        f"NX = {2 * n}",
        f"N2 = {n2}",
        f"M_IN = {m}",
        f"PARAMS = np.array({[float(v) for v in params]!r})",
        *[f"BUF_{k.upper()} = {L.offset(k)}" for k in ("x", "chi", "ref", "dt", "u", "tau", "z1", "z2", "psi_det")],
        f"ACTUATED_REF = np.array({_actuated_ref(plant)!r}, dtype=np.int64)  # state index -> set-point index (-1: none)",
        *[f"LOG_{k.upper()} = {v}" for k, v in cols.items()],
        "",
        "",
        "@njit(cache=True, nogil=True)",
        "def _zero_outputs(buf):",
        *zero_lines,
        "",
        "",
        "@njit(cache=True, nogil=True)",
        "def _law(buf):",
        '    """The law with the gains in the buffer\'s own slots."""',
    ]
    return emit.join_lines([header, body, tail, ["", ""], _chain_source(L).splitlines(), ["", ""],
                            rollout_source().splitlines()])


def _chain_source(L: KernelLayout) -> str:
    """``step(buf)``: one law, or the chain's switch and then the law of the stage in control.

    A chain (``buf[stages] > 0``) is a sequence of laws, the last the one that holds the
    equilibrium, each with its certified region ``V_i(e) = e^T P_i e <= rho_i``, e = x with
    the set point subtracted from the actuated coordinates (stage 0's region is everywhere).
    The stage in control is the last whose region holds the state; the one in control keeps
    it while ``V <= hysteresis * rho`` (no chattering on a region's edge). On a switch the
    stage's gains are copied into the law's slots and chi restarts at zero (each region is
    certified from chi = 0). Allocation-free; no branch on Python objects."""
    n1, n2 = L.n1, L.n2
    k = n2 * n1
    so = {name: L.stage_offset(0, name) - L.offset("stage_blocks")
          for name in ("K1", "K2", "c1", "c2", "lam", "sat", "psi_min", "rho", "P")}
    return f'''
STAGE0 = {L.offset("stage_blocks")}
STAGE_SIZE = {L.stage_size}
O_STAGES = {L.offset("stages")}
O_ACTIVE = {L.offset("active")}
O_HYST = {L.offset("hysteresis")}
O_GAINS = {L.offset("K1")}
N_GAINS = {2 * k + 3}
O_SAT = {L.offset("sat")}
O_PSI_MIN = {L.offset("psi_min")}
S_GAINS = {so["K1"]}
S_SAT = {so["sat"]}
S_PSI_MIN = {so["psi_min"]}
S_RHO = {so["rho"]}
S_P = {so["P"]}


@njit(cache=True, nogil=True)
def _region_value(buf, stage, act):
    """V_stage at the buffer's state, relative to the set point of the actuated coordinates."""
    base = STAGE0 + stage * STAGE_SIZE + S_P
    v = 0.0
    for i in range(NX):
        ei = buf[BUF_X + i]
        if act[i] >= 0:
            ei -= buf[BUF_REF + act[i]]
        acc = 0.0
        for j in range(NX):
            ej = buf[BUF_X + j]
            if act[j] >= 0:
                ej -= buf[BUF_REF + act[j]]
            acc += buf[base + i * NX + j] * ej
        v += ei * acc
    return v


@njit(cache=True, nogil=True)
def _select_stage(buf):
    count = int(buf[O_STAGES])
    cur = int(buf[O_ACTIVE])
    act = ACTUATED_REF
    sel = 0
    for i in range(count - 1, 0, -1):
        rho = buf[STAGE0 + i * STAGE_SIZE + S_RHO]
        if _region_value(buf, i, act) <= rho:
            sel = i
            break
    if cur > sel and cur < count:
        rho = buf[STAGE0 + cur * STAGE_SIZE + S_RHO]
        if _region_value(buf, cur, act) <= buf[O_HYST] * rho:
            sel = cur
    if sel != cur:
        base = STAGE0 + sel * STAGE_SIZE
        for i in range(N_GAINS):
            buf[O_GAINS + i] = buf[base + S_GAINS + i]
        for i in range(N2):
            buf[O_SAT + i] = buf[base + S_SAT + i]
            buf[BUF_CHI + i] = 0.0
        pm = buf[base + S_PSI_MIN]
        if pm > 0.0:
            buf[O_PSI_MIN] = pm
        buf[O_ACTIVE] = sel


@njit(cache=True, nogil=True)
def step(buf):
    """One control step: the chain's switch (if the buffer holds a chain), then the law."""
    if buf[O_STAGES] > 0.0:
        if not _finite(buf[BUF_X:BUF_X + NX], NX):
            _zero_outputs(buf)
            return {STATUS_NON_FINITE}
        _select_stage(buf)
    return _law(buf)
'''

