"""The LQR peer: a linear state feedback on the same linearisation, as a kernel with
the same buffer interface as the block backstepping law.

``tau = tau_eq - K (x - x_ref)``, clamped at the same input limit, where ``x_ref``
puts the actuated coordinates at the set point. ``K`` comes from the discrete
algebraic Riccati equation of the linearisation sampled with a zero-order hold at
the control period (a continuous design is unstable at 1 kHz for plants with
fast modes, e.g. the inertia wheel), with Bryson weights: ``Q = diag(1 / x_max^2)`` from the
state scales and ``R = rho * diag(1 / tau_max^2)`` from the input limit; ``rho``
is the one knob (the tuner picks it for the largest recoverable initial state,
so the comparison with the tuned law is fair).
"""

from __future__ import annotations

import numpy as np
import scipy.linalg

from plants.base import Plant

from .gains import LqrGains
from .layout import KernelLayout
from .linear import linearise
from .templates import Source, actuated_ref, kernel_preamble, rollout_source, stage_offsets, template_body


def default_state_scales(plant: Plant) -> np.ndarray:
    """Bryson scales: 0.5 (m or rad) for coordinates, 2 (per s) for velocities."""
    return np.concatenate([np.full(plant.n, 0.5), np.full(plant.n, 2.0)])


def design_lqr(plant: Plant, *, rho: float = 1.0, input_limit: tuple[float, ...] | None = None,
               state_scales: np.ndarray | None = None, dt: float = 1e-3) -> LqrGains:
    """Discrete LQR at period ``dt`` on the plant's linearisation; ValueError if not stabilisable."""
    from .numeric_linear import zoh

    lin = linearise(plant)
    scales = default_state_scales(plant) if state_scales is None else np.asarray(state_scales, dtype=float)
    limit = np.asarray(input_limit or plant.input_limit or [1.0] * len(plant.input_names), dtype=float)
    Q = np.diag(1.0 / scales**2)
    R = rho * np.diag(1.0 / limit**2)
    Ad, Bd = zoh(lin.A, lin.B, dt)
    # Weights of the continuous cost integrated over one period (first order).
    Qd, Rd = Q * dt, R * dt
    try:
        X = scipy.linalg.solve_discrete_are(Ad, Bd, Qd, Rd)
    except (np.linalg.LinAlgError, ValueError) as exc:
        raise ValueError(f"{plant.name}: no LQR (linearisation not stabilisable): {exc}") from None
    K = np.linalg.solve(Rd + Bd.T @ X @ Bd, Bd.T @ X @ Ad)
    if np.max(np.abs(np.linalg.eigvals(Ad - Bd @ K))) >= 1.0 or not np.all(np.isfinite(K)):
        raise ValueError(f"{plant.name}: the LQR does not stabilise the linearisation")
    return LqrGains(K=tuple(tuple(float(v) for v in row) for row in K), rho=float(rho),
                    source=f"discrete LQR at {1 / dt:g} Hz (Bryson weights, rho = {rho:g})")


def lqr_from_weights(plant: Plant, q_diag: np.ndarray, *, input_limit: tuple[float, ...] | None = None,
                     dt: float = 1e-3) -> LqrGains:
    """Discrete LQR with ``Q = diag(q_diag)`` and Bryson's ``R = diag(1 / tau_max^2)``."""
    from .numeric_linear import zoh

    lin = linearise(plant)
    limit = np.asarray(input_limit or plant.input_limit or [1.0] * len(plant.input_names), dtype=float)
    Q = np.diag(np.asarray(q_diag, dtype=float))
    R = np.diag(1.0 / limit**2)
    Ad, Bd = zoh(lin.A, lin.B, dt)
    try:
        X = scipy.linalg.solve_discrete_are(Ad, Bd, Q * dt, R * dt)
    except (np.linalg.LinAlgError, ValueError) as exc:
        raise ValueError(f"{plant.name}: no LQR (linearisation not stabilisable): {exc}") from None
    K = np.linalg.solve(R * dt + Bd.T @ X @ Bd, Bd.T @ X @ Ad)
    if not np.all(np.isfinite(K)) or np.max(np.abs(np.linalg.eigvals(Ad - Bd @ K))) >= 1.0:
        raise ValueError(f"{plant.name}: the LQR does not stabilise the linearisation")
    scales = default_state_scales(plant)
    rel = np.asarray(q_diag, dtype=float) * scales**2
    return LqrGains(K=tuple(tuple(float(v) for v in row) for row in K), rho=1.0,
                    source="discrete LQR at %g Hz, Q = diag(%s) / Bryson scales^2, R = 1 / u_max^2"
                    % (1 / dt, ", ".join(f"{v:.4g}" for v in rel)), Q=tuple(float(v) for v in q_diag))


def lqr_kernel_source(plant: Plant, tau_eq: np.ndarray) -> str:
    """Source of the LQR kernel module: ``step(buf)`` (``lqr_template.py``) plus the
    shared simulation loops."""
    L = KernelLayout(n=plant.n, n1=plant.n1, n2=plant.n2, m=len(plant.input_names), lqr=True)
    constants = {"TAU_EQ": Source(f"np.array({[float(v) for v in tau_eq]!r})"), "REF_OF": actuated_ref(plant),
                 "ACTUATED_REF": actuated_ref(plant), "O_K_LQR": L.offset("K_lqr"), **stage_offsets(L),
                 "S_K": L.stage_offset(0, "K") - L.offset("stage_blocks")}
    lines = kernel_preamble("rtctl.controller.lqr: LQR kernel", plant, L, constants)
    return "\n".join(lines) + "\n\n\n" + "\n\n".join(
        template_body(name) for name in ("stage_template.py", "lqr_template.py")) + "\n\n" + rollout_source()
