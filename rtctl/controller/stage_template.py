"""Template of a chain's switch, shared by the block backstepping kernel and the LQR kernel:
which stage is in control.

A chain (``buf[stages] > 0``) is a sequence of controllers, the last the one that holds the
equilibrium, each with its certified region ``V_i(e) = e^T P_i e <= rho_i``, e = x with the
set point subtracted from the actuated coordinates (stage 0's region is everywhere). The
stage in control is the last whose region holds the state; the one in control keeps it
while ``V <= hysteresis * rho`` (no chattering on a region's edge). What a switch copies
into the controller's own slots is each kernel's (``chain_template.py``,
``lqr_template.py``). Allocation-free; no branch on Python objects.

This file is not imported to be run: the generators append its text, without the
placeholder block, to each generated kernel module, whose preamble defines the offsets
(``STAGE0``, ``STAGE_SIZE``, ``S_RHO``, ``S_P``, ``O_*``) and ``ACTUATED_REF``
(:func:`rtctl.controller.templates.template_body`).
"""

from numba import njit

# rtctl: placeholders begin (the generated kernel module defines these)
NX = 1
BUF_X = BUF_REF = 0
STAGE0 = STAGE_SIZE = O_STAGES = O_ACTIVE = O_HYST = S_RHO = S_P = 0
ACTUATED_REF = None
# rtctl: placeholders end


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
def _stage_in_control(buf):
    """The stage that should be in control now (the buffer is not changed)."""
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
    return sel
