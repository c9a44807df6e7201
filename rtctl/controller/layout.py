"""The packed buffer the control kernel reads and writes: one float64 array.

One array argument per call is the cheapest way into a Numba function from a
Python loop (measured: ~250-450 ns for one array, ~1 us for eighteen scalars),
so every input and output of a control step lives at a fixed offset of a single
preallocated buffer. The layout depends only on the sizes of the plant.

Inputs (written by the caller):
    x        2n   state (q then p, the plant's model order)
    chi      n2   integral of z1 (the kernel advances it by dt * z1, see below)
    ref      n2   set point of the actuated coordinates
    dt       1    integration step for chi; 0 = the caller integrates chi itself
    K1, K2   n2*n1 each, row-major
    c1, c2, lam
    gam      1    the weight of z1 in the law's V, z2' = -gam z1 - c2 z2 (the book: 1)
    tau_max  m    symmetric clamp of each physical input (inf = none)
    psi_min  1    |det psi| below this is reported as PSI_SINGULAR
Outputs (written by the kernel):
    u        n2   normal-form input
    tau      m    physical input after the clamp (what to apply)
    tau_raw  m    physical input before the clamp
    z1, z2   n2 each
    psi_det  1
    saturated 1   1.0 when any input was clamped (chi then is not advanced: anti-windup)
Block backstepping kernels append (the generalised output and the chain):
    sat      n2   1/width of the saturation of each actuated error in z1:
                  z1 = sigma(q2 - r) - s(h), h = K1 q1 + K2 (p1 - g p2), sigma(e) = e / sqrt(1 + (sat e)^2)
                  (0: the book's linear z1)
    hsat     n2   1/bound of the saturation of h in z1: s(h) = h / sqrt(1 + (hsat h)^2) (0: s(h) = h)
    stages   1    number of stages of a chain (0: one law, the gains above)
    active   1    the stage in control (written by the kernel; -1 before the first step)
    hysteresis 1  a stage keeps control while V <= hysteresis * rho (>= 1)
    then MAX_STAGES blocks of STAGE_SIZE: the stage's K1, K2, c1, c2, lam, gam, sat, hsat, psi_min
    (0: the buffer's), rho (its region V(x - x_ref) <= rho; inf: everywhere) and P
    (2n x 2n, row-major, V(e) = e^T P e)
LQR kernels append instead:
    K_lqr    m*2n the state-feedback gain, row-major (tau = tau_eq - K_lqr (x - x_ref))
    stages, active, hysteresis   as above, for a chain of LQRs
    then MAX_STAGES blocks of STAGE_SIZE: the stage's K (m*2n), rho and P

Both kinds of kernel share every other offset, so the same simulation loops,
runtime loop and telemetry serve either.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

MAX_STAGES = 4  # stages a chain kernel holds

STATUS_OK = 0
STATUS_PSI_SINGULAR = 1
STATUS_NON_FINITE = 2
STATUS_NAMES = {STATUS_OK: "ok", STATUS_PSI_SINGULAR: "psi near-singular", STATUS_NON_FINITE: "non-finite"}


class PackedBlocks:
    """Named blocks packed one after another in a float64 buffer: ``offset``, ``slice`` and
    ``size`` by name. A subclass declares its blocks once (``blocks``: (name, size) in
    order) and where the first starts (``START``, after a header of named slots)."""

    START = 0

    @property
    def blocks(self) -> tuple[tuple[str, int], ...]:
        raise NotImplementedError

    def offset(self, name: str) -> int:
        at = self.START
        for block, size in self.blocks:
            if block == name:
                return at
            at += size
        raise KeyError(f"{type(self).__name__} has no block {name!r}")

    def slice(self, name: str) -> slice:
        start = self.offset(name)
        return slice(start, start + dict(self.blocks)[name])

    @property
    def size(self) -> int:
        return self.START + sum(size for _, size in self.blocks)


@dataclass(frozen=True)
class KernelLayout(PackedBlocks):
    """Offsets of every field of the packed kernel buffer for given sizes."""

    n: int
    n1: int
    n2: int
    m: int
    lqr: bool = False

    @property
    def stage_fields(self) -> tuple[tuple[str, int], ...]:
        """The slots of one stage block of a chain: a law's K1, K2, c1, c2, lam, gam, sat,
        hsat, psi_min, or an LQR's K; then its region's rho and P."""
        n, n1, n2 = self.n, self.n1, self.n2
        own = ((("K", self.m * 2 * n),) if self.lqr else
               (("K1", n2 * n1), ("K2", n2 * n1), ("c1", 1), ("c2", 1), ("lam", 1), ("gam", 1), ("sat", n2),
                ("hsat", n2), ("psi_min", 1)))
        return own + (("rho", 1), ("P", 4 * n * n))

    @property
    def stage_size(self) -> int:
        """Floats of one stage block of a chain."""
        return sum(size for _, size in self.stage_fields)

    def stage_offset(self, stage: int, name: str) -> int:
        """Offset of ``name`` inside stage block ``stage`` of a chain."""
        at = self.offset("stage_blocks") + stage * self.stage_size
        for field, size in self.stage_fields:
            if field == name:
                return at
            at += size
        raise KeyError(name)

    @property
    def blocks(self) -> tuple[tuple[str, int], ...]:
        n, n1, n2, m = self.n, self.n1, self.n2, self.m
        chain = [("stages", 1), ("active", 1), ("hysteresis", 1), ("stage_blocks", MAX_STAGES * self.stage_size)]
        if self.lqr:
            extra = [("K_lqr", m * 2 * n)] + chain
        else:
            extra = [("sat", n2), ("hsat", n2)] + chain
        return tuple([
            ("x", 2 * n), ("chi", n2), ("ref", n2), ("dt", 1),
            ("K1", n2 * n1), ("K2", n2 * n1), ("c1", 1), ("c2", 1), ("lam", 1), ("gam", 1),
            ("tau_max", m), ("psi_min", 1),
            ("u", n2), ("tau", m), ("tau_raw", m), ("z1", n2), ("z2", n2),
            ("psi_det", 1), ("saturated", 1),
        ] + extra)

    def new_buffer(self) -> np.ndarray:
        buf = np.zeros(self.size, dtype=np.float64)
        buf[self.slice("tau_max")] = np.inf
        buf[self.offset("gam")] = 1.0  # the book's law until gains say otherwise
        if not self.lqr:
            for stage in range(MAX_STAGES):
                buf[self.stage_offset(stage, "gam")] = 1.0
        buf[self.offset("active")] = -1.0
        buf[self.offset("hysteresis")] = 1.0
        return buf
