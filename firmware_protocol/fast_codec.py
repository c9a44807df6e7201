"""Fast message <-> data-bytes codec, compiled at import from cantools' signal table.

Why it exists: through cantools the per-cycle pair "encode COMMAND + decode
SENSOR" measured ~11 us median but ~20 us p99 on the 2-core lab machine,
right at the 20 us budget (``python -m firmware_protocol.bench``). Most of that
is generic bookkeeping in cantools (strict-mode checks by signal name,
bitstruct format dispatch, dict building). Here each message becomes a flat
list of (shift, mask, sign, conversion, range) taken from the cantools
``Signal`` objects, and the data bytes are one little-endian integer (not
``struct`` formats: SENSOR's 12-, 2- and 1-bit fields are not byte-aligned).
Decoding goes one step further: each message's list is unrolled into generated
straight-line Python (constants inlined), since SENSOR is decoded every cycle.

Nothing about the layout is written down here: bit positions, lengths,
signedness, scales and ranges all come from ``rig.dbc`` via cantools, and the
scaled<->raw conversion *is* cantools' own ``conversion`` object, so rounding
and float results are bit-identical (tested against :mod:`cantools_codec` on
random values of every signal). Messages with big-endian, float or
multiplexed signals are not compiled and go through cantools instead.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable

from cantools.database.can import Signal

from . import cantools_codec
from .errors import LengthError, SignalValueError
from .messages import Message
from .schema import SCHEMA_BY_CMD_ID, SCHEMA_BY_TYPE, FieldSpec, MessageSchema


@dataclass(frozen=True, slots=True)
class _SignalPlan:
    name: str
    shift: int  # LSB position in the little-endian integer of the data bytes
    mask: int
    sign_bit: int  # 0 for unsigned signals
    identity: bool  # physical == raw (integer scale 1, offset 0): skip the conversion call
    raw_to_scaled: Callable[..., Any]  # cantools' conversion, decode_choices=False
    scaled_to_raw: Callable[[Any], Any]  # cantools' numeric_scaled_to_raw
    choices: frozenset[int]  # raw values cantools accepts even outside [min, max]
    field: FieldSpec  # decode range check and field conversion, shared with cantools_codec


def _can_compile(schema: MessageSchema) -> bool:
    return not schema.dbc.is_multiplexed() and all(
        s.byte_order == "little_endian" and not s.is_float for s in schema.dbc.signals
    )


def _plan_signal(signal: Signal, field: FieldSpec) -> _SignalPlan:
    conversion = signal.conversion
    identity = (
        isinstance(conversion.scale, int) and isinstance(conversion.offset, int)
        and conversion.scale == 1 and conversion.offset == 0
    )
    return _SignalPlan(
        name=signal.name,
        shift=signal.start,
        mask=(1 << signal.length) - 1,
        sign_bit=(1 << (signal.length - 1)) if signal.is_signed else 0,
        identity=identity,
        raw_to_scaled=conversion.raw_to_scaled,
        scaled_to_raw=conversion.numeric_scaled_to_raw,
        choices=frozenset(conversion.choices or ()),
        field=field,
    )


class _CompiledMessage:
    """Encoder and decoder for one message type."""

    __slots__ = ("_schema", "_length", "_encode_plan", "_fields", "decode", "decode_values", "encode_values")

    def __init__(self, schema: MessageSchema) -> None:
        self._schema = schema
        self._length = schema.length
        plans = tuple(_plan_signal(schema.dbc.get_signal_by_name(f.name), f) for f in schema.fields)
        # Flattened tuples: attribute access on a plan object costs more than unpacking.
        # The physical bounds are cantools' strict-encode bounds (see FieldSpec).
        self._encode_plan = tuple(
            (p.name, p.shift, p.mask, -p.sign_bit, p.sign_bit - 1 if p.sign_bit else p.mask,
             p.scaled_to_raw, p.choices, p.field.lowest, p.field.highest)
            for p in plans
        )

        self._fields = tuple(p.name for p in plans)
        self.decode = self._generate_decoder(plans)  # type: ignore[method-assign]
        self.decode_values = self._generate_decoder(plans, as_values=True)
        self.encode_values = self._generate_encoder()

    def _generate_decoder(self, plans: tuple[_SignalPlan, ...], as_values: bool = False) -> Callable[[Any], Any]:
        """The decode plan unrolled into straight-line source for this message: for each
        signal, shift and mask, sign-extend, convert (cantools' own conversion), check the
        DBC range, convert to the field type; constants inlined, no loop, no per-field
        tuple unpacking, ``int()`` skipped on integer fields (the raw value already is
        one): SENSOR 2.4 -> 1.8 us. Tested equal to cantools on random bytes, errors too.

        ``as_values``: the same checks, but the result is the tuple of field values before
        the field conversion (an enum or flag as its int), not a message object. The
        control loop's SENSOR takes this path: the dataclass was half of a decode."""
        name = self._schema.dbc.name
        env: dict[str, Any] = {"_cls": self._schema.cls, "_LengthError": LengthError,
                               "_SignalValueError": SignalValueError, "_from_bytes": int.from_bytes}
        lines = ["def decode(data):",
                 f"    if len(data) != {self._length}:",
                 f"        raise _LengthError(f'{name} needs {self._length} data bytes, got {{len(data)}}')",
                 "    v = _from_bytes(data, 'little')"]
        for i, p in enumerate(plans):
            x = f"x{i}"
            lines.append(f"    {x} = (v >> {p.shift}) & {p.mask}")
            if p.sign_bit:
                lines.append(f"    if {x} & {p.sign_bit}:")
                lines.append(f"        {x} -= {p.mask + 1}")
            if not p.identity:
                env[f"_conv{i}"] = p.raw_to_scaled
                lines.append(f"    {x} = _conv{i}({x}, False)")
            env[f"_lo{i}"], env[f"_hi{i}"] = p.field.lowest, p.field.highest
            lines.append(f"    if not _lo{i} <= {x} <= _hi{i}:")
            lines.append(f"        raise _SignalValueError(f'{name}: value {{{x}}} outside [{{_lo{i}}}, {{_hi{i}}}]')")
            if p.field.to_field is int and p.identity:
                continue  # already an int
            if as_values and p.field.to_field is bool:
                continue  # a flag within its range is a valid bool
            env[f"_field{i}"] = p.field.to_field
            converted = f"_field{i}({x})" if as_values else f"{x} = _field{i}({x})"  # values: validate only
            lines += ["    try:",
                      f"        {converted}",
                      "    except (KeyError, ValueError):",
                      f"        raise _SignalValueError(f'{name}: {{{x}}} is not a valid value') from None"]
        values = ", ".join(f"x{i}" for i in range(len(plans)))
        lines.append(f"    return ({values},)" if as_values else f"    return _cls({values})")
        exec(compile("\n".join(lines), f"<fast_codec decode {name}>", "exec"), env)  # noqa: S102 - our own source
        return env["decode"]

    def _generate_encoder(self) -> Callable[..., bytes]:
        """``encode_values(*field values)``, the encode plan unrolled into straight-line
        source like the decoders: for each signal, cantools' own conversion to raw, its
        strict range rule (a raw value from the value table skips the range check), the
        bit-width check, then shift and mask. ``encode(msg)`` is this on the message's
        fields; the control loop calls it directly with its per-cycle COMMAND's values."""
        name = self._schema.dbc.name
        env: dict[str, Any] = {"_SignalValueError": SignalValueError}
        params = [f"v{i}" for i in range(len(self._encode_plan))]
        lines = [f"def encode_values({', '.join(params)}):", "    packed = 0"]
        for i, (field, shift, mask, raw_lo, raw_hi, to_raw, choices, lowest, highest) in enumerate(self._encode_plan):
            v = params[i]
            env.update({f"_to_raw{i}": to_raw, f"_choices{i}": choices, f"_lo{i}": lowest, f"_hi{i}": highest})
            lines += ["    try:",
                      f"        raw = _to_raw{i}({v})",
                      f"        in_range = raw in _choices{i} or _lo{i} <= {v} <= _hi{i}",
                      "    except (ValueError, OverflowError, TypeError) as exc:  # NaN, infinity, not a number",
                      f"        raise _SignalValueError(f'cannot encode {name}.{field}={{{v}!r}}: {{exc}}') from None",
                      "    if not in_range:",
                      f"        raise _SignalValueError(f'{name}.{field}={{{v}!r}} outside [{{_lo{i}}}, {{_hi{i}}}]')",
                      # only reachable if rig.dbc gives a [min|max] wider than the bit field
                      f"    if not {raw_lo} <= raw <= {raw_hi}:",
                      f"        raise _SignalValueError(f'{name}.{field} raw {{raw}} does not fit its bits')",
                      f"    packed |= (raw & {mask}) << {shift}"]
        lines.append(f"    return packed.to_bytes({self._length}, 'little')")
        exec(compile("\n".join(lines), f"<fast_codec encode {name}>", "exec"), env)  # noqa: S102 - our own source
        return env["encode_values"]

    def encode(self, msg: Message) -> bytes:
        return self.encode_values(*[getattr(msg, field) for field in self._fields])


_COMPILED_BY_TYPE: dict[type, _CompiledMessage] = {
    cls: _CompiledMessage(schema) for cls, schema in SCHEMA_BY_TYPE.items() if _can_compile(schema)
}
_COMPILED_BY_CMD_ID: tuple[_CompiledMessage | None, ...] = tuple(
    None if schema is None else _COMPILED_BY_TYPE.get(schema.cls) for schema in SCHEMA_BY_CMD_ID
)
_CMD_ID_BY_TYPE: dict[type, int] = {cls: schema.cmd_id for cls, schema in SCHEMA_BY_TYPE.items()}

COMPILED_MESSAGE_TYPES: frozenset[type] = frozenset(_COMPILED_BY_TYPE)
"""Message types the fast path handles (all others fall back to cantools)."""


def encode_payload(msg: Message) -> tuple[int, bytes]:
    """Return ``(cmd_id, data)`` for ``msg``; ProtocolError if a value does not fit its signal."""
    compiled = _COMPILED_BY_TYPE.get(type(msg))
    if compiled is None:
        return cantools_codec.encode_payload(msg)
    return _CMD_ID_BY_TYPE[type(msg)], compiled.encode(msg)


def field_names(cls: type) -> tuple[str, ...]:
    """The field order of ``cls``'s value tuples."""
    return tuple(f.name for f in SCHEMA_BY_TYPE[cls].fields)


def values_decoder(cls: type) -> Callable[[Any], tuple]:
    """The generated decoder of ``cls``'s data bytes into a tuple of field values, in the
    field order of the message (enums and flags as ints); ProtocolError as ``decode_payload``."""
    return _COMPILED_BY_TYPE[cls].decode_values


def values_encoder(cls: type) -> Callable[..., bytes]:
    """The generated encoder of ``cls``'s field values (positional, field order) into data
    bytes, equal to ``encode_payload(cls(*values))[1]``."""
    return _COMPILED_BY_TYPE[cls].encode_values


def decode_payload(cmd_id: int, data: bytes | bytearray | memoryview) -> Message:
    """Decode the data bytes of message ``cmd_id``; ProtocolError on anything malformed."""
    compiled = _COMPILED_BY_CMD_ID[cmd_id] if 0 <= cmd_id < len(_COMPILED_BY_CMD_ID) else None
    if compiled is None:
        return cantools_codec.decode_payload(cmd_id, data)
    return compiled.decode(data)
