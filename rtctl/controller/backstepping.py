"""The block backstepping law of the book's chapter 3, derived by sympy for any plant.

For the collocated normal form ``q1'' = f(q, p) + g(q) u``, ``q2'' = u`` (n1
unactuated, n2 actuated coordinates), gains ``K1, K2`` (n2 x n1), ``c1, c2, lambda``,
the coupling ``gamma`` (the book: 1) and the saturation ``b`` (n2, the generalised output
of Remark 3.1):

    z1    = sigma_b(q2 - r) - s_a(h),  h = K1 q1 + K2 (p1 - g p2)   the book: K1 = K2 = K, a = b = 0
    sigma_b(e) = e / sqrt(1 + b^2 e^2)                    (linear for b = 0, bounded by 1/b)
    s_a(h)     = h / sqrt(1 + a^2 h^2)                    (linear for a = 0, bounded by 1/a)
    z1'   = L1(q, p)                                      no u: z1 has relative degree 2
    alpha = -c1 z1 - lambda chi,   chi' = z1              the virtual control for z1'
    z2    = z1' - alpha = L1 + c1 z1 + lambda chi         so z1' = z2 - c1 z1 - lambda chi
    z2'   = L2 + psi u + c1 L1 + lambda z1,   L2 = (dL1/dq) p + (dL1/dp1) f,
            psi = (dL1/dp1) g + dL1/dp2
    u     = psi^-1 [ -(gamma + lambda) z1 - c2 z2 - c1 L1 - L2 ]

which gives ``z2' = -gamma z1 - c2 z2`` and ``V = (gamma lambda chi^2 + gamma z1^2 + z2^2) / 2``
with ``V' = -gamma c1 z1^2 - c2 z2^2``. The book's ``V`` weighs z1 and z2 alike (gamma = 1):
its (z1, z2) poles, ``s^2 + (c1 + c2) s + gamma + c1 c2``, then have an imaginary part of at
most 1, which keeps every linear loop with faster oscillating poles (a cart-pole LQR peer's,
-5.2 +- 3.9j, -1.7 +- 1.2j) out of the law's reach; a weight gamma > 0 on z1 places any
pair (docs/book-errata.md). For b = 0 and gamma = 1 this is exactly the book's
``h = K1 p1 + K2 (f - D(g) p2)`` form (L1 = p2 - h, psi = I - (dh/dp1) g - dh/dp2,
L2 = Phi = -((dh/dq) p + (dh/dp1) f), u = psi^-1 [-(1 - c1^2 + lambda) z1 - (c1 + c2) z2
+ lambda c1 chi - Phi]); the saturation lets the actuated coordinate's error pull on z1
with a bounded weight (a cart far from its set point does not ask for the pendulum's
whole input), and its derivative enters the law by the same differentiation. The
saturation ``a`` of h bounds what the unactuated state asks of the actuated coordinate
(z1 = 0 puts it within 1/a of its set point): from the VTOL's 2 rad roll the position is
then not asked to follow the roll into psi = 0, and the TORA's rotor stays inside the
half-turn where its coupling ``m r cos(theta)`` (and psi) keeps its sign
(tests/test_output_bound.py). Since ``(p1 - g p2)'`` has no u, neither saturation changes z1's
relative degree, and where s_a saturates (s_a' -> 0) psi tends to I.
``D(g)`` is the time derivative of ``g`` along the flow, ``sum_k dg/dq_k p_k``.
``r`` is a constant set point of the actuated coordinates.

Nothing here is specific to a plant: f and g come from
:meth:`plants.base.Plant.normal_form`. The expanded formulas the book prints for
each case study are never used (they contain errors; docs/book-errata.md).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import Mapping

import sympy as sp

from plants.base import NormalForm, Plant


@dataclass(frozen=True)
class GainStructure:
    """Which entries of K1 and K2 are free (True) or fixed at zero (False)."""

    K1: tuple[tuple[bool, ...], ...]
    K2: tuple[tuple[bool, ...], ...]

    @staticmethod
    def full(n2: int, n1: int) -> "GainStructure":
        row = tuple([True] * n1)
        return GainStructure(K1=tuple([row] * n2), K2=tuple([row] * n2))


@dataclass(frozen=True)
class LawSymbols:
    """The symbols the law's expressions are written in."""

    q: sp.Matrix
    p: sp.Matrix
    chi: sp.Matrix
    ref: sp.Matrix
    K1: sp.Matrix
    K2: sp.Matrix
    c1: sp.Symbol
    c2: sp.Symbol
    lam: sp.Symbol
    gam: sp.Symbol         # the weight of z1 in V (the book: 1)
    sat: sp.Matrix
    hsat: sp.Matrix
    params: Mapping[str, sp.Symbol]


@dataclass(frozen=True)
class LawExpressions:
    """The law as sympy expressions over :class:`LawSymbols`.

    ``psi`` and ``rhs`` define ``u`` by ``psi u = rhs`` (solved numerically in
    the kernel); ``tau = input_offset + input_gain u`` is the physical input.
    """

    symbols: LawSymbols
    normal_form: NormalForm
    z1: sp.Matrix
    L1: sp.Matrix          # z1' (no u)
    alpha: sp.Matrix
    z2: sp.Matrix
    psi: sp.Matrix
    L2: sp.Matrix          # the u-free part of L1' (the book's Phi for b = 0)
    rhs: sp.Matrix
    input_offset: sp.Matrix
    input_gain: sp.Matrix


def _gain_matrix(prefix: str, mask: tuple[tuple[bool, ...], ...]) -> sp.Matrix:
    return sp.Matrix([
        [sp.Symbol(f"{prefix}_{i}{j}", real=True) if free else sp.Integer(0) for j, free in enumerate(row)]
        for i, row in enumerate(mask)
    ])


def time_derivative_of(g: sp.Matrix, q: sp.Matrix, p: sp.Matrix) -> sp.Matrix:
    """D(g) = sum_k dg/dq_k p_k: the derivative of g(q) along the motion."""
    return sum((sp.diff(g, qk) * pk for qk, pk in zip(q, p)), sp.zeros(*g.shape))


@functools.lru_cache(maxsize=None)
def derive_law(plant: Plant, structure: GainStructure | None = None) -> LawExpressions:
    """Derive z1, z2, psi, Phi and the control for ``plant`` by machine."""
    nf = plant.normal_form()
    n1, n2 = plant.n1, plant.n2
    structure = structure or GainStructure.full(n2, n1)
    K1 = _gain_matrix("K1", structure.K1)
    K2 = _gain_matrix("K2", structure.K2)
    if K1.shape != (n2, n1) or K2.shape != (n2, n1):
        raise ValueError(f"{plant.name}: gain structure must be {n2} x {n1}")
    c1, c2, lam, gam = sp.symbols("c1 c2 lam gam", real=True)
    chi = sp.Matrix([sp.Symbol(f"chi{i}", real=True) for i in range(n2)])
    ref = sp.Matrix([sp.Symbol(f"ref{i}", real=True) for i in range(n2)])
    model = plant.physical_model()
    q, p = model.q, model.p
    q1, q2, p1, p2, f, g = nf.q1, nf.q2, nf.p1, nf.p2, nf.f, nf.g

    sat = sp.Matrix([sp.Symbol(f"sat{i}", real=True) for i in range(n2)])
    err = q2 - ref
    sigma = sp.Matrix([err[i] / sp.sqrt(1 + sat[i] ** 2 * err[i] ** 2) for i in range(n2)])
    hsat = sp.Matrix([sp.Symbol(f"hsat{i}", real=True) for i in range(n2)])
    h = K1 * q1 + K2 * (p1 - g * p2)
    z1 = sigma - sp.Matrix([h[i] / sp.sqrt(1 + hsat[i] ** 2 * h[i] ** 2) for i in range(n2)])
    # z1 has relative degree 2: its p-dependence is through p1 - g p2, so u drops out of z1'
    L1 = z1.jacobian(q) * p + z1.jacobian(p1) * f
    alpha = -c1 * z1 - lam * chi
    z2 = L1 - alpha
    dL1_dp1 = L1.jacobian(p1)
    psi = dL1_dp1 * g + L1.jacobian(p2)
    L2 = L1.jacobian(q) * p + dL1_dp1 * f
    rhs = -(gam + lam) * z1 - c2 * z2 - c1 * L1 - L2
    return LawExpressions(
        symbols=LawSymbols(q=q, p=p, chi=chi, ref=ref, K1=K1, K2=K2, c1=c1, c2=c2, lam=lam, gam=gam, sat=sat,
                           hsat=hsat,
                           params=model.params),
        normal_form=nf,
        z1=z1, L1=L1, alpha=alpha, z2=z2, psi=psi, L2=L2, rhs=rhs,
        input_offset=nf.alpha, input_gain=nf.beta,
    )
