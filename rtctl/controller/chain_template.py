"""Template of a block backstepping kernel's ``step(buf)``: one law, or the chain's
switch and then the law of the stage in control.

A chain (``buf[stages] > 0``) is a sequence of laws, the last the one that holds the
equilibrium, each with its certified region ``V_i(e) = e^T P_i e <= rho_i``, e = x with
the set point subtracted from the actuated coordinates (stage 0's region is everywhere).
The stage in control is the last whose region holds the state; the one in control keeps
it while ``V <= hysteresis * rho`` (no chattering on a region's edge). On a switch the
stage's gains are copied into the law's slots and chi restarts at zero (each region is
certified from chi = 0). Allocation-free; no branch on Python objects.

This file is not imported to be run: :mod:`rtctl.controller.codegen` appends its text,
without the placeholder block, to each generated kernel module after the law
(``_law``, ``_zero_outputs``) and the preamble's offsets (``STAGE0``, ``S_*``, ``O_*``;
:func:`rtctl.controller.templates.template_body`); ``_finite`` comes with the
simulation loops' template.
"""

from numba import njit

from rtctl.controller.layout import STATUS_NON_FINITE

# rtctl: placeholders begin (the generated kernel module defines these)
NX = N2 = 1
BUF_X = BUF_CHI = BUF_REF = 0
STAGE0 = STAGE_SIZE = O_STAGES = O_ACTIVE = O_HYST = O_GAINS = N_GAINS = O_SAT = O_HSAT = O_PSI_MIN = 0
S_GAINS = S_SAT = S_HSAT = S_PSI_MIN = S_RHO = S_P = 0
ACTUATED_REF = None
_law = _zero_outputs = _finite = None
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
            buf[O_HSAT + i] = buf[base + S_HSAT + i]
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
            return STATUS_NON_FINITE
        _select_stage(buf)
    return _law(buf)
