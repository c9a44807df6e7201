"""The wrapped cycle counter: what goes on the wire for cycle k, and the signed distance
of two counters.

SYNC, SENSOR and COMMAND carry the cycle counter k modulo 2**16 (the width
comes from rig.dbc). 16 bits wrap after 65.5 s at 1 kHz, so counters are
compared by their *signed* distance modulo 2**16: any two counters less than
32768 cycles apart are ordered unambiguously, and the wrap from 65535 to 0 is
just "one step forward". The full classification (gap, duplicate, late, stale,
resync) is specified in docs/protocol.md; its reference implementation, against
which the runtime is tested, is tests/protocol_reference.py.
"""

from __future__ import annotations

from .dbc import dbc_message

CYCLE_BITS: int = dbc_message("SYNC").get_signal_by_name("cycle").length
CYCLE_MODULUS: int = 1 << CYCLE_BITS


def wire_cycle(k: int) -> int:
    """The on-wire counter for the unbounded host cycle number ``k``."""
    return k % CYCLE_MODULUS


def cycle_delta(newer: int, older: int, modulus: int = CYCLE_MODULUS) -> int:
    """Signed distance ``newer - older`` of two wrapped counters, in [-modulus/2, modulus/2)."""
    half = modulus // 2
    return (newer - older + half) % modulus - half
