"""Template of a block backstepping kernel's ``step(buf)``: one law, or the chain's
switch and then the law of the stage in control.

A chain (``buf[stages] > 0``) is a sequence of laws, the last the one that holds the
equilibrium; which stage is in control is ``stage_template.py``'s. On a switch the
stage's gains are copied into the law's slots and chi restarts at zero (each region is
certified from chi = 0). Allocation-free; no branch on Python objects.

This file is not imported to be run: :mod:`rtctl.controller.codegen` appends its text,
without the placeholder block, to each generated kernel module after the law
(``_law``, ``_zero_outputs``), the stage template and the preamble's offsets (``STAGE0``,
``S_*``, ``O_*``; :func:`rtctl.controller.templates.template_body`); ``_finite`` comes
with the simulation loops' template.
"""

from numba import njit

from rtctl.controller.layout import STATUS_NON_FINITE

# rtctl: placeholders begin (the generated kernel module defines these)
NX = N2 = 1
BUF_X = BUF_CHI = 0
STAGE0 = STAGE_SIZE = O_STAGES = O_ACTIVE = O_GAINS = N_GAINS = O_SAT = O_HSAT = O_PSI_MIN = 0
S_GAINS = S_SAT = S_HSAT = S_PSI_MIN = 0
_law = _zero_outputs = _finite = _stage_in_control = None
# rtctl: placeholders end


@njit(cache=True, nogil=True)
def _select_stage(buf):
    """The chain's switch (``stage_template.py``): a new stage's law into the law's slots."""
    cur = int(buf[O_ACTIVE])
    sel = _stage_in_control(buf)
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
