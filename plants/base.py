"""The plant contract: what every model of ``plants`` provides, and the generic
derivation of the collocated normal form from the physical model.

A plant module describes the physics once, as ``M(q) q'' = F(q, p, tau)`` with
``F`` affine in the physical inputs ``tau`` (force, torque, thrust). Everything
else -- the split into unactuated ``q1`` / actuated ``q2``, the normal form

    q1'' = f(q, p) + g(q) u,     q2'' = u,

and the input map ``tau = alpha(q, p) + beta(q) u`` back to the physical input --
is derived here by sympy, the same way for every plant, so that no plant carries
a hand-expanded formula (the book's contain errors; see docs/book-errata.md).

Coordinates are chosen by each plant so that the equilibrium to stabilise is the
origin ``q = 0, p = 0`` (upright for the inverted plants, hanging for the crane).

Importing this module does not import sympy: symbolic work is done on demand, so
that a process that only needs compiled kernels from the disk cache starts fast.
"""

from __future__ import annotations

import functools
import hashlib
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Callable, Mapping, Sequence

if TYPE_CHECKING:  # pragma: no cover - typing only
    import sympy


@dataclass(frozen=True)
class BookGains:
    """The gains a case study of the book uses, in this project's law.

    ``K`` is the n2 x n1 matrix of the book's z1 = q2 - K (q1 + p1 - g p2); the
    book's form has K1 = K2 = K.  ``source`` says where in the book they stand and
    how they were mapped (docs/book-errata.md has the details).
    """

    K: tuple[tuple[float, ...], ...]
    c1: float
    c2: float
    lam: float
    source: str = ""


@dataclass(frozen=True)
class PhysicalModel:
    """``M(q) q'' = F(q, p, tau)`` as sympy matrices over the given symbols."""

    q: "sympy.Matrix"      # n x 1 generalised coordinates (model order)
    p: "sympy.Matrix"      # n x 1 their velocities
    tau: "sympy.Matrix"    # m x 1 physical inputs
    params: Mapping[str, "sympy.Symbol"]
    mass_matrix: "sympy.Matrix"   # n x n
    forces: "sympy.Matrix"        # n x 1, affine in tau


@dataclass(frozen=True)
class NormalForm:
    """The collocated normal form and the input map, as sympy expressions.

    ``x1 = (q1, p1)`` unactuated, ``x2 = (q2, p2)`` actuated:
    ``q1'' = f + g u``, ``q2'' = u``, ``tau = alpha + beta u``.
    """

    q1: "sympy.Matrix"
    q2: "sympy.Matrix"
    p1: "sympy.Matrix"
    p2: "sympy.Matrix"
    u: "sympy.Matrix"
    f: "sympy.Matrix"        # n1 x 1
    g: "sympy.Matrix"        # n1 x n2
    alpha: "sympy.Matrix"    # m x 1
    beta: "sympy.Matrix"     # m x n2
    params: Mapping[str, "sympy.Symbol"]


@dataclass(frozen=True, eq=False)  # identity hash: symbolic results are cached per instance
class Plant:
    """One plant of the book: metadata, defaults and the physics.

    ``dynamics(q, p, tau, P)`` receives dicts of sympy symbols keyed by name and
    returns ``(M, F)`` with ``M q'' = F`` in the order of ``q_names``.
    """

    name: str
    title: str
    q_names: tuple[str, ...]
    unactuated: tuple[str, ...]
    actuated: tuple[str, ...]
    input_names: tuple[str, ...]
    input_units: tuple[str, ...]
    params: Mapping[str, float]
    param_units: Mapping[str, str]
    dynamics: Callable[..., tuple["sympy.Matrix", "sympy.Matrix"]]
    equilibrium: str
    book_gains: BookGains
    book_initial_condition: Mapping[str, float]
    book_section: str
    input_limit: tuple[float, ...] | None = None
    book_duration_s: float = 10.0
    # The physical limit's horizon where the default (3 s with unlimited inputs, 4 s with a
    # limit) is too short for the plant to come to rest at all (the TORA's platform).
    limit_horizon_s: float | None = None
    notes: str = ""
    state_units: Mapping[str, str] = field(default_factory=dict)
    # Physical limits of the rig on coordinates, |q| <= limit (e.g. the cart's rail): a run
    # that leaves them did not converge, whatever it does afterwards. Coordinates not named
    # here have none (a wheel or an arm may turn many times on its way to rest).
    state_limits: Mapping[str, float] = field(default_factory=dict)
    # The state in which the pendulum hangs at rest, where a swing-up starts (empty: the
    # plant has no such start, e.g. the crane, whose zero already hangs)
    hanging: Mapping[str, float] = field(default_factory=dict)
    # The swinging pendulum's energy, E = I w^2 / 2 + G (cos(theta) - 1) with theta the
    # unactuated angle from upright and w its rate: (I, G) of the parameter values, the
    # inertia about the pivot and the gravity moment m g l (None: no swing-up)
    pendulum: Callable[[Mapping[str, float]], tuple[float, float]] | None = None

    def __post_init__(self) -> None:
        if set(self.unactuated) | set(self.actuated) != set(self.q_names):
            raise ValueError(f"{self.name}: unactuated + actuated must be exactly q_names")
        if set(self.unactuated) & set(self.actuated):
            raise ValueError(f"{self.name}: a coordinate cannot be both actuated and unactuated")
        if len(self.input_names) != len(self.actuated):
            raise ValueError(f"{self.name}: one physical input per actuated coordinate is required")
        K = self.book_gains.K
        if len(K) != self.n2 or any(len(row) != self.n1 for row in K):
            raise ValueError(f"{self.name}: book gains K must be {self.n2} x {self.n1}")
        unknown = set(self.book_initial_condition) - set(self.state_names)
        if unknown:
            raise ValueError(f"{self.name}: initial condition names unknown states {sorted(unknown)}")
        if set(self.hanging) - set(self.state_names):
            raise ValueError(f"{self.name}: the hanging state names unknown states {sorted(set(self.hanging))}")
        unknown = set(self.state_limits) - set(self.q_names)
        if unknown or not all(v > 0 for v in self.state_limits.values()):
            raise ValueError(f"{self.name}: state limits must be > 0 and name coordinates, got {dict(self.state_limits)}")

    # -- sizes and names -------------------------------------------------------------
    @property
    def n(self) -> int:
        return len(self.q_names)

    @property
    def n1(self) -> int:
        return len(self.unactuated)

    @property
    def n2(self) -> int:
        return len(self.actuated)

    @property
    def p_names(self) -> tuple[str, ...]:
        return tuple(f"{q}_dot" for q in self.q_names)

    @property
    def state_names(self) -> tuple[str, ...]:
        """State vector order used everywhere numeric: all q, then all p (model order)."""
        return self.q_names + self.p_names

    @property
    def unactuated_index(self) -> tuple[int, ...]:
        return tuple(self.q_names.index(n) for n in self.unactuated)

    @property
    def actuated_index(self) -> tuple[int, ...]:
        return tuple(self.q_names.index(n) for n in self.actuated)

    @property
    def encoder_channels(self) -> tuple[tuple[int, str], tuple[int, str]]:
        """What a rig of two encoders and one motor reads, as (coordinate index, unit): the
        first encoder the actuated coordinate, the second the unactuated one (the rule the
        runtime and the HIL rig both follow; a coordinate without a declared unit is an angle)."""
        def channel(i: int) -> tuple[int, str]:
            return i, self.state_units.get(self.q_names[i], "rad")
        return channel(self.actuated_index[0]), channel(self.unactuated_index[0])

    def __reduce__(self):
        """Sent to another process (a Dask worker) by name: the plant is the registry's."""
        from . import get

        if get(self.name) is not self:
            raise TypeError(f"{self.name}: only the registry's plant (plants.get) can be sent by name")
        return get, (self.name,)

    def param_vector(self, overrides: Mapping[str, float] | None = None) -> list[float]:
        """Parameter values in declaration order, with overrides applied and checked."""
        values = dict(self.params)
        for key, value in (overrides or {}).items():
            if key not in values:
                raise KeyError(f"{self.name} has no parameter {key!r}; known: {', '.join(values)}")
            if not math.isfinite(float(value)):
                raise ValueError(f"{self.name}: parameter {key} must be finite, got {value!r}")
            values[key] = float(value)
        return [float(values[k]) for k in self.params]

    def pendulum_constants(self, overrides: Mapping[str, float] | None = None) -> tuple[float, float]:
        """(I, G) of :attr:`pendulum` at the parameter values; ValueError if it has none."""
        if self.pendulum is None:
            raise ValueError(f"{self.name}: the plant declares no swinging pendulum")
        values = dict(zip(self.params, self.param_vector(overrides)))
        inertia, moment = self.pendulum(values)
        return float(inertia), float(moment)

    def initial_state(self, overrides: Mapping[str, float] | None = None) -> list[float]:
        """The book's initial condition (zeros where it gives none) with overrides."""
        ic = {name: 0.0 for name in self.state_names}
        ic.update(self.book_initial_condition)
        for key, value in (overrides or {}).items():
            if key not in ic:
                raise KeyError(f"{self.name} has no state {key!r}; states: {', '.join(self.state_names)}")
            ic[key] = float(value)
        return [ic[n] for n in self.state_names]

    def source_fingerprint(self) -> str:
        """A hash of the plant models' source: part of every cache key.

        All modules of the ``plants`` package are hashed, not only the one that
        defines ``dynamics``: plants share code (the crane reuses the cart-pole's
        bodies, the pendubot the acrobot's links), and a stale kernel after an edit
        of a shared module would be a silent wrong answer.
        """
        return _package_fingerprint()

    # -- symbolic ----------------------------------------------------------------------
    def physical_model(self) -> PhysicalModel:
        """Build ``M q'' = F`` with one sympy symbol per coordinate, velocity, input, parameter."""
        return _physical_model(self)

    def normal_form(self) -> NormalForm:
        """The collocated normal form and input map, derived from ``physical_model``."""
        return _normal_form(self)



@functools.lru_cache(maxsize=1)
def _package_fingerprint() -> str:
    here = Path(__file__).parent
    digest = hashlib.sha256()
    for path in sorted(here.glob("*.py")):
        digest.update(path.name.encode())
        digest.update(path.read_bytes())
    return digest.hexdigest()[:16]


@functools.lru_cache(maxsize=None)
def _physical_model(plant: Plant) -> PhysicalModel:
    import sympy as sp

    q = {n: sp.Symbol(n, real=True) for n in plant.q_names}
    p = {n: sp.Symbol(f"{n}_dot", real=True) for n in plant.q_names}
    tau = {n: sp.Symbol(n, real=True) for n in plant.input_names}
    P = {n: sp.Symbol(n, real=True) for n in plant.params}
    M, F = plant.dynamics(q, p, tau, P)
    M, F = sp.Matrix(M), sp.Matrix(F)
    if M.shape != (plant.n, plant.n) or F.shape != (plant.n, 1):
        raise ValueError(f"{plant.name}: dynamics must return an n x n M and an n x 1 F")
    return PhysicalModel(
        q=sp.Matrix([q[n] for n in plant.q_names]),
        p=sp.Matrix([p[n] for n in plant.q_names]),
        tau=sp.Matrix([tau[n] for n in plant.input_names]),
        params=P,
        mass_matrix=M,
        forces=F,
    )


def _simplify(expr: "sympy.Expr") -> "sympy.Expr":
    """Cheap, predictable simplification (full ``simplify`` is too slow on 3-DOF models)."""
    import sympy as sp

    return sp.cancel(sp.together(expr))


@functools.lru_cache(maxsize=None)
def _normal_form(plant: Plant) -> NormalForm:
    import sympy as sp

    model = plant.physical_model()
    tau = model.tau
    zero_tau = {t: 0 for t in tau}
    # Accelerations q'' = a(q, p) + b(q, p) tau; LU solve keeps expressions smaller than inv().
    acc = model.mass_matrix.LUsolve(model.forces)
    a = acc.subs(zero_tau).applyfunc(_simplify)
    b = acc.jacobian(tau).applyfunc(_simplify)
    i1, i2 = list(plant.unactuated_index), list(plant.actuated_index)
    a1, a2 = a.extract(i1, [0]), a.extract(i2, [0])
    b1, b2 = b.extract(i1, list(range(b.cols))), b.extract(i2, list(range(b.cols)))
    if sp.simplify(b2.det()) == 0:
        raise ValueError(f"{plant.name}: the inputs do not act on the actuated coordinates (b2 singular)")
    b2_inv = b2.inv().applyfunc(_simplify)
    u = sp.Matrix([sp.Symbol(f"u{j}", real=True) for j in range(plant.n2)])
    g = (b1 * b2_inv).applyfunc(_simplify)
    f = (a1 - g * a2).applyfunc(_simplify)
    alpha = (-b2_inv * a2).applyfunc(_simplify)
    beta = b2_inv
    q, p = model.q, model.p
    return NormalForm(
        q1=q.extract(i1, [0]), q2=q.extract(i2, [0]),
        p1=p.extract(i1, [0]), p2=p.extract(i2, [0]),
        u=u, f=f, g=g, alpha=alpha, beta=beta, params=model.params,
    )


def lagrangian_dynamics(
    kinetic: "sympy.Expr",
    potential: "sympy.Expr",
    q: Sequence["sympy.Symbol"],
    p: Sequence["sympy.Symbol"],
    generalized_forces: Sequence["sympy.Expr"],
) -> tuple["sympy.Matrix", "sympy.Matrix"]:
    """Euler-Lagrange equations ``M q'' = F`` from T(q, p), V(q) and the forces.

    ``generalized_forces[i]`` is the non-conservative generalised force on q[i]
    (inputs mapped through the virtual work, minus dissipation).
    """
    import sympy as sp

    q, p = list(q), list(p)
    L = kinetic - potential
    dL_dp = sp.Matrix([sp.diff(L, pi) for pi in p])
    M = dL_dp.jacobian(p).applyfunc(sp.simplify)
    # d/dt(dL/dp) = M q'' + (d(dL/dp)/dq) p ; so M q'' = Q + dL/dq - (d(dL/dp)/dq) p
    dL_dq = sp.Matrix([sp.diff(L, qi) for qi in q])
    coriolis = dL_dp.jacobian(q) * sp.Matrix(p)
    F = (sp.Matrix(generalized_forces) + dL_dq - coriolis).applyfunc(sp.expand)
    return M, F
