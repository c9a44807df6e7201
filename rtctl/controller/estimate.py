"""State estimation from quantised encoder counts: a steady-state Kalman filter on the
plant's linearisation, driven by the input actually applied.

Why not differences of counts: at 1 kHz one count of a 2048-count encoder
(3.07 mrad) is a velocity step of 3 rad/s, so differenced velocities are noise
that a high-gain law turns into force chatter (an independent prototype measured
2-5 N rms through a 10 ms filter, 0.06-0.09 N rms with this filter).

Model, discretised with a zero-order hold at the control period ``dt``::

    x[k+1] = Ad x[k] + Bd (tau[k] - tau_eq) + w,    y[k] = C x[k] + v

with ``C`` picking the measured coordinates, ``v`` the quantisation noise
(variance ``res^2 / 12``) and ``w`` a process noise for what the linear model
misses. The gain ``L`` solves the discrete Riccati equation once; the filter itself
runs in one place, the loop's compiled estimator (:mod:`rtctl.controller.cycle_estimator`), which
the digital simulations call too.
"""

from __future__ import annotations

import os
import tempfile
from dataclasses import dataclass

import numpy as np
from numba import njit

from plants import codegen
from plants.base import Plant

from .layout import PackedBlocks
from .numeric_linear import linear_model, solve_dare, zoh


@dataclass(frozen=True)
class KalmanDesign:
    """The filter's matrices (state order: q then p, model order; measure all q)."""

    Ad: np.ndarray   # 2n x 2n
    Bd: np.ndarray   # 2n x m
    L: np.ndarray    # 2n x n (steady-state gain, measurement update form)
    tau_eq: np.ndarray
    resolution: np.ndarray  # n, quantisation step of each coordinate (0: exact)
    dt: float
    # after a restart or a detected push: the time-varying gains L_0 .. L_{S-1} (S x 2n x n),
    # then L again; a push is an innovation beyond ``push`` (n, coordinate units; 0: never)
    schedule: np.ndarray | None = None
    push: np.ndarray | None = None
    # a reading that moved ``gate`` per period more than predicted (n, coordinate units; 0:
    # never) is an encoder glitch: the prediction is kept instead, for at most ``gate_hold``
    # measurements in a row, after which the reading is the rig's (a push)
    gate: np.ndarray | None = None
    gate_hold: int = 0

    def gain_schedule(self) -> np.ndarray:
        n = self.L.shape[1]
        return np.zeros((0, self.L.shape[0], n)) if self.schedule is None else self.schedule

    def push_thresholds(self) -> np.ndarray:
        return np.zeros(self.L.shape[1]) if self.push is None else self.push

    def gate_thresholds(self) -> np.ndarray:
        return np.zeros(self.L.shape[1]) if self.gate is None else self.gate


# The re-convergence after a restart or a push (see design_kalman). A steady-state gain
# tuned for little force at rest is slow (0.09 1/s^2 on the cart-pole: 133 ms for the
# velocities), and a push it has not seen meets a filter that believes the pendulum is at
# rest: the digital region lost a third of what exact states recover that way.
PUSH_COUNTS = 2.0            # an innovation beyond this many counts on an unactuated encoder is a push
RESTART_VELOCITY_SIGMA = 2.0  # what the filter assumes it knows of a velocity then (units/s)
SCHEDULE_SECONDS = 0.25       # how long the time-varying gains run before the steady one
# Encoder glitches (a corrupted read: many counts for a few samples, then the true count
# again; the HIL's [faults] glitch_*). A filter that has run quietly predicts the balancing
# pendulum to a fraction of a count per period (a 0.5 rad/s hit moves it 0.5 mrad, a sixth
# of a count, in the first millisecond), so there a reading that moved 6 counts more than
# predicted in one period is no motion of the rig. Taken as a push it ran the schedule's
# gains on a 40-count glitch: tens of rad/s, the law asking for kilonewtons, the clamp's 6 N
# for the glitch's length. Where the gate is open: cycle_estimator.fold.
GATE_COUNTS = 6.0             # a reading that moved this many counts per period beyond the prediction
GATE_HOLD_S = 0.008           # ... is held off for at most this long in a row, then believed


@dataclass(frozen=True)
class MatsLayout(PackedBlocks):
    """The estimator's matrices in one float64 array, each row-major: for n coordinates, m
    inputs and a gain schedule of ``steps`` gains. The compiled estimator
    (:mod:`rtctl.controller.cycle_estimator`) reads each block at the offset this table
    gives, kept in its state buffer's header."""

    n: int
    m: int
    steps: int

    @classmethod
    def of(cls, kf: KalmanDesign) -> "MatsLayout":
        return cls(n=kf.L.shape[1], m=kf.Bd.shape[1], steps=kf.gain_schedule().shape[0])

    @property
    def blocks(self) -> tuple[tuple[str, int], ...]:
        n, nx, m = self.n, 2 * self.n, self.m
        return (("Ad", nx * nx), ("Bd", nx * m), ("L", nx * n), ("tau_eq", m), ("push", n),
                ("gate", n + 1), ("schedule", self.steps * nx * n))


def estimator_mats(kf: KalmanDesign) -> np.ndarray:
    """The matrices the compiled estimator takes, packed by :class:`MatsLayout`."""
    layout = MatsLayout.of(kf)
    mats = np.empty(layout.size, dtype=np.float64)
    gate = np.append(kf.gate_thresholds(), float(kf.gate_hold))  # the thresholds, then the hold
    for name, value in (("Ad", kf.Ad), ("Bd", kf.Bd), ("L", kf.L), ("tau_eq", kf.tau_eq),
                        ("push", kf.push_thresholds()), ("gate", gate), ("schedule", kf.gain_schedule())):
        mats[layout.slice(name)] = np.asarray(value, dtype=np.float64).ravel()
    return mats


def design_kalman(plant: Plant, dt: float, resolution: np.ndarray, *,
                  accel_noise: float = 0.1, params: list[float] | None = None,
                  push_counts: float = PUSH_COUNTS, gate_counts: float = GATE_COUNTS) -> KalmanDesign:
    """The Kalman filter for encoders of the given resolution on every coordinate.

    ``accel_noise`` (1/s^2 units of the coordinate) is the standard deviation of
    the unmodelled acceleration per step: larger trusts the encoders more.

    Beside the steady gain, the Kalman gains of the first ``SCHEDULE_SECONDS`` after the
    filter knows the positions to a count and the velocities only to
    ``RESTART_VELOCITY_SIGMA``: what it runs after a restart (arming) and after a push, an
    innovation beyond ``push_counts`` counts on an unactuated coordinate's encoder (0:
    never; exact sensors are never pushed). The filter then re-learns the velocities in
    tens of milliseconds instead of the steady gain's hundreds, and at rest, where
    innovations stay within a count, it is the quiet steady filter. A reading on such an
    encoder that moved ``gate_counts`` counts per period more than predicted (0: never) is a
    glitch, held off for up to ``GATE_HOLD_S``.

    The design is numpy alone (:mod:`rtctl.controller.numeric_linear`), so the daemon
    needs neither sympy nor scipy, and it is kept in the generated-code cache (keyed like
    the kernels, by the plants' source and every input here).
    """
    values = tuple(plant.param_vector() if params is None else params)
    res = tuple(float(r) for r in np.asarray(resolution, dtype=float))
    key = codegen.cache_key("kalman-numpy", plant.name, plant.source_fingerprint(), values,
                            float(dt), res, float(accel_noise), float(push_counts), RESTART_VELOCITY_SIGMA,
                            SCHEDULE_SECONDS, float(gate_counts), GATE_HOLD_S)
    path = codegen.cache_dir() / f"rtctl_kalman_{key}.npz"
    try:
        with np.load(path) as f:
            return KalmanDesign(Ad=f["Ad"], Bd=f["Bd"], L=f["L"], tau_eq=f["tau_eq"], resolution=f["resolution"],
                                dt=float(f["dt"]), schedule=f["schedule"], push=f["push"], gate=f["gate"],
                                gate_hold=int(f["gate_hold"]))
    except (OSError, KeyError, ValueError):
        pass
    design = _design_kalman(plant, dt, np.asarray(resolution, dtype=float), accel_noise, list(values), push_counts,
                            gate_counts)
    fd, tmp = tempfile.mkstemp(dir=path.parent, suffix=".npz")
    with os.fdopen(fd, "wb") as fh:
        np.savez(fh, Ad=design.Ad, Bd=design.Bd, L=design.L, tau_eq=design.tau_eq, resolution=design.resolution,
                 dt=design.dt, schedule=design.gain_schedule(), push=design.push_thresholds(),
                 gate=design.gate_thresholds(), gate_hold=design.gate_hold)
    os.replace(tmp, path)  # atomic: a concurrent reader sees all of it or nothing
    return design


def _design_kalman(plant: Plant, dt: float, resolution: np.ndarray, accel_noise: float,
                   params: list[float], push_counts: float = PUSH_COUNTS,
                   gate_counts: float = GATE_COUNTS) -> KalmanDesign:
    A, B, tau_eq = linear_model(plant, params)
    n = plant.n
    Ad, Bd = zoh(A, B, dt)
    C = np.hstack([np.eye(n), np.zeros((n, n))])
    res = np.asarray(resolution, dtype=float)
    # quantisation noise, floored so an exact sensor still gives a well-posed Riccati equation
    Rv = np.diag(np.maximum(res, 1e-7) ** 2 / 12.0)
    G = np.vstack([0.5 * dt**2 * np.eye(n), dt * np.eye(n)])
    Qw = G @ (accel_noise**2 * np.eye(n)) @ G.T + 1e-12 * np.eye(2 * n)
    P = solve_dare(Ad, C, Qw, Rv)
    L = P @ C.T @ np.linalg.inv(C @ P @ C.T + Rv)
    # the time-varying gains from "positions to a count, velocities unknown" (the posterior
    # at a restart); a push re-runs them from wherever the estimate is
    Pk = np.diag(np.concatenate([np.diag(Rv), np.full(n, RESTART_VELOCITY_SIGMA**2)]))
    steps = int(round(SCHEDULE_SECONDS / dt))
    schedule = np.zeros((steps, 2 * n, n))
    for k in range(steps):
        Pm = Ad @ Pk @ Ad.T + Qw
        Lk = Pm @ C.T @ np.linalg.inv(C @ Pm @ C.T + Rv)
        schedule[k] = Lk
        Pk = (np.eye(2 * n) - Lk @ C) @ Pm
    # pushes are looked for on the unactuated coordinates, where a disturbance shows and the
    # estimate is slowest; on an actuated one the model's own misses (friction, the motor,
    # the moment a force lands) pass a few counts of a fine encoder in normal motion: on the
    # HIL cart (0.02 mm a count) they restarted the schedule 26 times in a demo run, each a
    # force spike to the limit
    push, gate = np.zeros(n), np.zeros(n)
    for i in plant.unactuated_index:
        push[i] = float(push_counts) * res[i] if res[i] > 0.0 else 0.0
        gate[i] = float(gate_counts) * res[i] if res[i] > 0.0 else 0.0
    return KalmanDesign(Ad=Ad, Bd=Bd, L=L, tau_eq=tau_eq.copy(), resolution=res, dt=dt, schedule=schedule,
                        push=push, gate=gate, gate_hold=int(round(GATE_HOLD_S / dt)))


@njit(cache=True, nogil=True)
def quantise(q, resolution, out):
    """Encoder reading: each coordinate rounded to its resolution (0 = exact)."""
    for i in range(q.shape[0]):
        r = resolution[i]
        out[i] = q[i] if r == 0.0 else r * np.floor(q[i] / r + 0.5)


def no_estimator(plant: Plant) -> KalmanDesign:
    """Placeholder arrays for runs that feed the true state to the controller."""
    n, m = plant.n, len(plant.input_names)
    return KalmanDesign(Ad=np.zeros((2 * n, 2 * n)), Bd=np.zeros((2 * n, m)), L=np.zeros((2 * n, n)),
                        tau_eq=np.zeros(m), resolution=np.zeros(n), dt=0.0)
