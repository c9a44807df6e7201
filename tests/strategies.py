"""Valid protocol messages for tests, derived from rig.dbc.

Hypothesis strategies (``messages_of``, ``any_message``) plus a plain seeded
sampler (``random_message``) for cheap fixed pools, e.g. as fuzzing seeds or
to cross-check the C code. For tests in any package (protocol, runtime, HIL).
Needs ``hypothesis``, a test dependency only, so the runtime never imports
this module.
"""

from __future__ import annotations

import enum
import random
import typing
from typing import Any

from hypothesis import strategies as st

from firmware_protocol.messages import ALL_MESSAGE_TYPES, Message
from firmware_protocol.schema import SCHEMA_BY_TYPE


def raw_bounds(signal: Any) -> tuple[int, int]:
    """Raw integer range of a signal's DBC ``[min|max]``."""
    conversion = signal.conversion
    return (
        round((signal.minimum - conversion.offset) / conversion.scale),
        round((signal.maximum - conversion.offset) / conversion.scale),
    )


def field_values(cls: type, name: str) -> st.SearchStrategy[Any]:
    """Valid physical values of field ``name`` of message class ``cls``.

    Scaled (float) signals are drawn on their raw grid, so a value survives
    encode/decode exactly.
    """
    schema = SCHEMA_BY_TYPE[cls]
    signal = schema.dbc.get_signal_by_name(name)
    hint = typing.get_type_hints(cls)[name]
    low, high = raw_bounds(signal)
    if isinstance(hint, type) and issubclass(hint, enum.IntFlag):
        return st.integers(low, high).map(hint)
    if isinstance(hint, type) and issubclass(hint, enum.Enum):
        return st.sampled_from([member for member in hint if low <= member.value <= high])
    if hint is bool:
        return st.booleans()
    if hint is float:
        return st.integers(low, high).map(lambda raw: signal.conversion.raw_to_scaled(raw, False))
    return st.integers(low, high)


def messages_of(cls: type) -> st.SearchStrategy[Message]:
    """Valid instances of one message class."""
    schema = SCHEMA_BY_TYPE[cls]
    return st.builds(cls, **{spec.name: field_values(cls, spec.name) for spec in schema.fields})


def any_message() -> st.SearchStrategy[Message]:
    """Valid instances of any message class."""
    return st.one_of([messages_of(cls) for cls in ALL_MESSAGE_TYPES])


def random_message(rng: random.Random, cls: type) -> Message:
    """A uniformly random valid instance of ``cls`` (scaled values on their raw grid)."""
    schema = SCHEMA_BY_TYPE[cls]
    hints = typing.get_type_hints(cls)
    values = []
    for spec in schema.fields:
        signal = schema.dbc.get_signal_by_name(spec.name)
        hint = hints[spec.name]
        low, high = raw_bounds(signal)
        if isinstance(hint, type) and issubclass(hint, enum.IntFlag):
            values.append(hint(rng.randint(low, high)))
        elif isinstance(hint, type) and issubclass(hint, enum.Enum):
            values.append(rng.choice([m for m in hint if low <= m.value <= high]))
        elif hint is bool:
            values.append(rng.random() < 0.5)
        elif hint is float:
            values.append(signal.conversion.raw_to_scaled(rng.randint(low, high), False))
        else:
            values.append(rng.randint(low, high))
    return cls(*values)
