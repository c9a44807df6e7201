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
  slots), the kernel contract of docs/architecture.md for one law or a chain alike
  (the template ``chain_template.py``);
- the closed-loop simulation loops of :mod:`rtctl.sim.rollout`, compiled against
  this ``step`` and the plant's ``rhs`` (the template ``rollout_template.py``).

Only ``_law``'s statements are generated here; the rest is template modules after one
preamble of constants (:mod:`rtctl.controller.templates`).
"""

from __future__ import annotations

import sympy as sp

from plants import codegen as emit
from plants.base import Plant

from .backstepping import LawExpressions
from .layout import STATUS_NON_FINITE, STATUS_OK, STATUS_PSI_SINGULAR, KernelLayout
from .templates import Source, actuated_ref, kernel_preamble, rollout_source, stage_offsets, template_body


def _solve_lines(n2: int, indent: str) -> list[str]:
    """Cramer's rule for psi u = r, printed for the size n2 (det already computed)."""
    P = sp.Matrix(n2, n2, lambda i, j: sp.Symbol(f"psi{i}{j}"))
    r = sp.Matrix([sp.Symbol(f"r{i}") for i in range(n2)])
    adj_r = (P.adjugate() * r) if n2 > 1 else r
    return [f"{indent}u{i} = ({sp.pycode(adj_r[i])}) * inv_det" for i in range(n2)]


def _det_expr(n2: int) -> str:
    P = sp.Matrix(n2, n2, lambda i, j: sp.Symbol(f"psi{i}{j}"))
    return sp.pycode(P.det(method="berkowitz").expand())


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
    for sym, key in ((s.c1, "c1"), (s.c2, "c2"), (s.lam, "lam"), (s.gam, "gam")):
        names[sym] = f"buf[{L.offset(key)}]"
    for i in range(n2):
        names[s.sat[i]] = f"buf[{L.offset('sat') + i}]"
        names[s.hsat[i]] = f"buf[{L.offset('hsat') + i}]"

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
    constants = {"PARAMS": Source(f"np.array({[float(v) for v in params]!r})"),
                 "ACTUATED_REF": actuated_ref(plant), **chain_offsets(L)}
    header = kernel_preamble("rtctl.controller.codegen: block backstepping kernel", plant, L, constants) + [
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
    return emit.join_lines([header, body, tail, ["", ""], template_body("stage_template.py").splitlines(), ["", ""],
                            template_body("chain_template.py").splitlines(), ["", ""], rollout_source().splitlines()])


def chain_offsets(L: KernelLayout) -> dict[str, int]:
    """The offsets ``chain_template.py`` reads besides :func:`stage_offsets`: the law's slots
    (``O_*``) and where a stage's law lies in its block (``S_*``)."""
    stage = {name: L.stage_offset(0, name) - L.offset("stage_blocks") for name in ("K1", "sat", "hsat", "psi_min")}
    return {**stage_offsets(L), "O_GAINS": L.offset("K1"), "N_GAINS": 2 * L.n2 * L.n1 + 4, "O_SAT": L.offset("sat"),
            "O_HSAT": L.offset("hsat"), "O_PSI_MIN": L.offset("psi_min"), "S_GAINS": stage["K1"],
            "S_SAT": stage["sat"], "S_HSAT": stage["hsat"], "S_PSI_MIN": stage["psi_min"]}
