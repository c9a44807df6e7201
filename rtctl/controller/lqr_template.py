"""Template of the LQR peer's ``step(buf)``: ``tau = tau_eq - K (x - x_ref)``, clamped.

A chain of LQRs (``buf[stages] > 0``) switches as the law's chain does
(``stage_template.py``): on a switch the stage's K is copied into the gain's slots.

This file is not imported to be run: :func:`rtctl.controller.lqr.lqr_kernel_source`
appends its text, without the placeholder block, to the generated LQR kernel module,
whose preamble defines the sizes, the buffer's offsets (``BUF_*``, ``O_K_LQR``), the
equilibrium input ``TAU_EQ`` and ``REF_OF`` (state index -> set-point index, -1: none)
(:func:`rtctl.controller.templates.template_body`). It writes the same outputs as the
law's kernel (u, z1, z2 zero; det psi one), so the loop, the simulator and the logs
treat both alike.
"""

import math

from numba import njit

from rtctl.controller.layout import STATUS_NON_FINITE, STATUS_OK

# rtctl: placeholders begin (the generated LQR kernel module defines these)
NX = N2 = M_IN = 1
BUF_X = BUF_REF = BUF_TAU_MAX = BUF_U = BUF_TAU = BUF_TAU_RAW = BUF_Z1 = BUF_Z2 = BUF_PSI_DET = BUF_SATURATED = 0
O_K_LQR = O_STAGES = O_ACTIVE = STAGE0 = STAGE_SIZE = S_K = 0
TAU_EQ = REF_OF = None
_stage_in_control = None
# rtctl: placeholders end


@njit(cache=True, nogil=True)
def _select_lqr_stage(buf):
    """The chain's switch: a new stage's K into the gain's slots."""
    cur = int(buf[O_ACTIVE])
    sel = _stage_in_control(buf)
    if sel != cur:
        base = STAGE0 + sel * STAGE_SIZE + S_K
        for i in range(M_IN * NX):
            buf[O_K_LQR + i] = buf[base + i]
        buf[O_ACTIVE] = sel


@njit(cache=True, nogil=True)
def step(buf):
    for i in range(NX):
        if not math.isfinite(buf[BUF_X + i]):
            for j in range(M_IN):
                buf[BUF_TAU + j] = 0.0
                buf[BUF_TAU_RAW + j] = 0.0
            return STATUS_NON_FINITE
    if buf[O_STAGES] > 0.0:
        _select_lqr_stage(buf)
    saturated = False
    for j in range(M_IN):
        acc = TAU_EQ[j]
        for i in range(NX):
            xi = buf[BUF_X + i]
            r = REF_OF[i]
            if r >= 0:
                xi -= buf[BUF_REF + r]
            acc -= buf[O_K_LQR + j * NX + i] * xi
        lim = buf[BUF_TAU_MAX + j]
        applied = min(max(acc, -lim), lim)
        if applied != acc:
            saturated = True
        buf[BUF_TAU_RAW + j] = acc
        buf[BUF_TAU + j] = applied
    for i in range(N2):
        buf[BUF_U + i] = 0.0
        buf[BUF_Z1 + i] = 0.0
        buf[BUF_Z2 + i] = 0.0
    buf[BUF_PSI_DET] = 1.0
    buf[BUF_SATURATED] = 1.0 if saturated else 0.0
    return STATUS_OK
