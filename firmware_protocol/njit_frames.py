"""The host's per-cycle frames in Numba-compiled code: SENSOR in, SYNC and COMMAND out,
as whole serial frames or as a CAN frame's data bytes. This is the hot path's codec;
cantools (:mod:`cantools_codec`) is the oracle these are tested against and the cold
path for every other message, and the C codec (``c/``) is the firmware's.

Why it exists: ``rtctl profile`` measured the control loop's SYNC -> COMMAND on a pty
at 1.3-1.6x the raw ping-pong's p99, and the Python between SENSOR read and COMMAND
written, measured in place, was ~16 us a cycle, ~5 us of it the SENSOR frame
(``cobs.decode``, the CRC, the signal decoder) and ~3.5 us the COMMAND frame. Each of
those is a handful of Python calls, slow when the cycle's code runs cache-cold. Here
each is one call through a compiled entry point.

What is and is not hand-written:
* the layout (ids, bit positions, widths, signedness, scales, ranges) is read from
  ``rig.dbc`` through cantools' signal objects; nothing is restated here;
* the CRC table is built with the standard library's ``binascii.crc_hqx`` (entry
  ``b`` is the CRC of the single byte ``b`` from 0, which is what the table-driven
  form needs), so only the six-line table walk is ours;
* COBS is ours (the ``cobs`` library cannot be called from compiled code): ~20
  lines, tested byte for byte against ``cobs.encode``/``cobs.decode`` and the
  whole frames against :func:`encode_serial` / :class:`SerialStreamDecoder` (cantools
  underneath) on random input. The libraries stay the reference and every other
  path's code.

Every function declines rather than raises: a frame that is not exactly one intact
SENSOR (or data bytes that are not a valid one), or a value a SYNC or COMMAND cannot
carry, returns 0 (the classes: None), and the caller takes the library path, which counts
the frame or raises the codec's own error. The control loop's compiled decision calls them
inside its own call (:mod:`rtctl.runtime.cycle_decision`).
"""

from __future__ import annotations

import binascii
import math
from typing import Any

import numpy as np
from numba import njit, types

from .ids import arbitration_id
from .messages import Command, Sensor, Sync
from .schema import SCHEMA_BY_TYPE
from .serial_framing import CRC_INIT, ID_BYTES, MAX_WIRE_FRAME

# entry b: CRC-16/IBM-3740 register after shifting byte b in from 0 (crc_hqx with init 0)
CRC_TABLE = np.array([binascii.crc_hqx(bytes([b]), 0) for b in range(256)], dtype=np.int64)


@njit(cache=True, nogil=True)
def crc16(buf, start, end, table):
    """CRC-16/IBM-3740 (init CRC_INIT, 0xFFFF) of ``buf[start:end]``, table-driven."""
    crc = CRC_INIT
    for i in range(start, end):
        crc = ((crc << 8) & 0xFFFF) ^ table[((crc >> 8) ^ buf[i]) & 0xFF]
    return crc


@njit(cache=True, nogil=True)
def cobs_decode(src, start, end, dst):
    """COBS-decode ``src[start:end]`` into ``dst``; the decoded length, or -1 where the
    ``cobs`` library raises DecodeError (a zero byte, a block past the end)."""
    i = start
    o = 0
    while i < end:
        code = src[i]
        if code == 0:
            return -1
        i += 1
        for _ in range(code - 1):
            if i >= end:
                return -1
            b = src[i]
            if b == 0:
                return -1
            dst[o] = b
            o += 1
            i += 1
        if code < 0xFF and i < end:
            dst[o] = 0
            o += 1
    return o


@njit(cache=True, nogil=True)
def cobs_encode(src, n, dst, start):
    """COBS-encode ``src[:n]`` (n < 254) into ``dst`` from ``start``; the end index."""
    code_at = start
    o = start + 1
    code = 1
    for i in range(n):
        b = src[i]
        if b == 0:
            dst[code_at] = code
            code_at = o
            o += 1
            code = 1
        else:
            dst[o] = b
            o += 1
            code += 1
    dst[code_at] = code
    return o


# -- the work arrays' layouts -------------------------------------------------------------
# Each plan is one flat array (what a compiled function takes without boxing): a header,
# then one row per DBC signal; the names below are the slots, the only place they are
# written down (sensor_plan / host_plan build by them, the compiled code reads by them).
# Numba freezes module-level ints into the compiled code as constants.

# SENSOR plan, int64: header, rows, then the decoded values (one per signal).
S_ID_LO, S_ID_HI, S_DATA_BYTES, S_SIGNALS = range(4)
S_HEADER = 4
R_SHIFT, R_MASK, R_SIGN_BIT, R_RAW_LO, R_RAW_HI = range(5)
S_ROW = 5

# Host plan (SYNC, COMMAND), float64: the values to send first (C_SIGNALS, then one per
# signal, written by the caller each cycle), then a header at ``1 + signals``, then rows.
C_SIGNALS = 0
C_VALUES = 1
H_ID_LO, H_ID_HI, H_DATA_BYTES, H_SIGNALS = range(4)
C_HEADER = 4
W_SHIFT, W_MASK, W_SCALE, W_OFFSET, W_LOWEST, W_HIGHEST, W_RAW_LO, W_RAW_HI = range(8)
C_ROW = 8


# -- SENSOR in -------------------------------------------------------------------------


@njit(cache=True, nogil=True)
def _sensor_signals(data, start, work):
    """The SENSOR's signals from its data bytes ``data[start:start + data bytes]`` into the
    work array's tail; the signal count, or 0 when a value is outside its signal's range."""
    v = np.uint64(0)
    for i in range(work[S_DATA_BYTES]):
        v |= np.uint64(data[start + i]) << np.uint64(8 * i)
    signals = work[S_SIGNALS]
    out = S_HEADER + S_ROW * signals
    for s in range(signals):
        p = S_HEADER + S_ROW * s
        x = np.int64((v >> np.uint64(work[p + R_SHIFT])) & np.uint64(work[p + R_MASK]))
        sign_bit = work[p + R_SIGN_BIT]
        if sign_bit != 0 and x & sign_bit:
            x -= work[p + R_MASK] + 1
        if x < work[p + R_RAW_LO] or x > work[p + R_RAW_HI]:
            return 0
        work[out + s] = x
    return signals


@njit(cache=True, nogil=True)
def sensor_from_frame(chunk, work, tmp, table):
    """Decode ``chunk`` if it is exactly one intact SENSOR frame for the work array's id:
    the values into the work array's tail, and the signal count returned; else 0."""
    n = len(chunk)
    if n < 4 or n > tmp.size + 2 or chunk[0] != 0 or chunk[n - 1] != 0:
        return 0
    m = cobs_decode(chunk, 1, n - 1, tmp)
    data_len = work[S_DATA_BYTES]
    if m != ID_BYTES + data_len + 2:
        return 0
    body = m - 2
    if crc16(tmp, 0, body, table) != (tmp[body] << 8 | tmp[body + 1]):
        return 0
    if tmp[0] != work[S_ID_LO] or tmp[1] != work[S_ID_HI]:
        return 0
    return _sensor_signals(tmp, ID_BYTES, work)


@njit(cache=True, nogil=True)
def sensor_from_payload(data, work):
    """Decode a CAN frame's data bytes as a SENSOR (the caller has matched its id): the
    values into the work array's tail, and the signal count returned; 0 for a wrong
    length or a value outside its signal's range."""
    if len(data) != work[S_DATA_BYTES]:
        return 0
    return _sensor_signals(data, 0, work)


@njit(cache=True, nogil=True)
def sensor_value(work, index):
    """The decoded value of SENSOR signal ``index`` (field order) after ``sensor_from_frame``."""
    return work[S_HEADER + S_ROW * work[S_SIGNALS] + index]


def sensor_plan(node_id: int) -> np.ndarray | None:
    """The work array for SENSOR frames from ``node_id``, or None when some SENSOR signal
    is not a plain integer the compiled decoder can check by its range alone."""
    schema = SCHEMA_BY_TYPE[Sensor]
    rows = []
    for spec in schema.fields:
        signal = schema.dbc.get_signal_by_name(spec.name)
        conv = signal.conversion
        if signal.byte_order != "little_endian" or signal.is_float or conv.scale != 1 or conv.offset != 0:
            return None
        lo, hi = math.ceil(spec.lowest), math.floor(spec.highest)
        if isinstance(spec.to_field, type) and issubclass(spec.to_field, int) and spec.to_field not in (int, bool):
            # an enum or flag field: every raw value in range must be a member
            try:
                for raw in range(lo, hi + 1):
                    spec.to_field(raw)
            except (KeyError, ValueError):
                return None
        rows.append(_slots(S_ROW, {R_SHIFT: signal.start, R_MASK: (1 << signal.length) - 1,
                                   R_SIGN_BIT: (1 << (signal.length - 1)) if signal.is_signed else 0,
                                   R_RAW_LO: lo, R_RAW_HI: hi}))
    arb = arbitration_id(node_id, schema.cmd_id).to_bytes(ID_BYTES, "little")
    head = _slots(S_HEADER, {S_ID_LO: arb[0], S_ID_HI: arb[1], S_DATA_BYTES: schema.length, S_SIGNALS: len(rows)})
    return np.array(head + [x for row in rows for x in row] + [0] * len(rows), dtype=np.int64)


def _slots(size: int, values: dict[int, Any]) -> list:
    """A header or row of ``size`` slots from {slot: value}; every slot must be given."""
    if sorted(values) != list(range(size)):
        raise ValueError(f"a plan row needs slots 0..{size - 1}, got {sorted(values)}")
    return [values[i] for i in range(size)]


class SensorFrameReader:
    """Decode the cycle's SENSOR read for one node in one compiled call."""

    def __init__(self, node_id: int) -> None:
        plan = sensor_plan(node_id)
        self.available = plan is not None
        self._work = plan if plan is not None else np.zeros(S_HEADER, dtype=np.int64)
        self._values = self._work[len(self._work) - int(self._work[S_SIGNALS]):] if plan is not None else self._work[:0]
        self._tmp = np.zeros(MAX_WIRE_FRAME, dtype=np.uint8)
        self._call = entry_point(sensor_from_frame, (types.Bytes(types.uint8, 1, "C", readonly=True), _I64, _U8, _I64))
        self._call(b"", self._work, self._tmp, CRC_TABLE)  # loaded from the cache now, not in a cycle

    def read(self, chunk: bytes) -> tuple[int, ...] | None:
        """The SENSOR's field values (field order, enums and flags as ints) when ``chunk``
        is exactly one intact, in-range SENSOR frame from this node; else None."""
        if not self.available or not self._call(chunk, self._work, self._tmp, CRC_TABLE):
            return None
        return tuple(self._values.tolist())


# -- SYNC and COMMAND out -----------------------------------------------------------------
# One layout (the float64 host plan above) for both host messages of the cycle.


@njit(cache=True, nogil=True)
def plan_payload(work, out, start):
    """Encode the work array's values as its message's data bytes into ``out[start:]``;
    their count, or 0 when a value is not finite or outside its signal (the library
    path raises)."""
    signals = int(work[C_SIGNALS])
    head = C_VALUES + signals
    data_len = int(work[head + H_DATA_BYTES])
    v = np.uint64(0)
    for s in range(signals):
        p = head + C_HEADER + C_ROW * s
        value = work[C_VALUES + s]
        if not (work[p + W_LOWEST] <= value <= work[p + W_HIGHEST]):  # NaN fails too
            return 0
        raw = np.int64(round((value - work[p + W_OFFSET]) / work[p + W_SCALE]))
        if raw < work[p + W_RAW_LO] or raw > work[p + W_RAW_HI]:
            return 0
        v |= (np.uint64(raw) & np.uint64(work[p + W_MASK])) << np.uint64(work[p + W_SHIFT])
    for i in range(data_len):
        out[start + i] = np.uint8((v >> np.uint64(8 * i)) & np.uint64(0xFF))
    return data_len


@njit(cache=True, nogil=True)
def plan_frame(work, out, table, body):
    """Encode the work array's values as one whole wire frame into ``out``; its length,
    or 0 when a value is not finite or outside its signal (the library path raises)."""
    head = C_VALUES + int(work[C_SIGNALS])
    data_len = plan_payload(work, body, ID_BYTES)
    if data_len == 0:
        return 0
    body[0] = np.uint8(work[head + H_ID_LO])
    body[1] = np.uint8(work[head + H_ID_HI])
    n = ID_BYTES + data_len
    crc = crc16(body, 0, n, table)
    body[n] = np.uint8(crc >> 8)
    body[n + 1] = np.uint8(crc & 0xFF)
    out[0] = 0
    end = cobs_encode(body, n + 2, out, 1)
    out[end] = 0
    return end + 1


@njit(cache=True, nogil=True)
def command_frame_of(work, cycle, force, out, table, body):
    """``plan_frame`` for COMMAND(cycle, force) (``command_plan`` checks that these
    are COMMAND's fields, in this order)."""
    work[C_VALUES] = cycle
    work[C_VALUES + 1] = force
    return plan_frame(work, out, table, body)


@njit(cache=True, nogil=True)
def command_payload_of(work, cycle, force, out):
    """``plan_payload`` for COMMAND(cycle, force): the CAN frame's data bytes."""
    work[C_VALUES] = cycle
    work[C_VALUES + 1] = force
    return plan_payload(work, out, 0)


@njit(cache=True, nogil=True)
def sync_frame_of(work, cycle, out, table, body):
    """``plan_frame`` for SYNC(cycle) (``sync_plan`` checks that this is SYNC's field)."""
    work[C_VALUES] = cycle
    return plan_frame(work, out, table, body)


@njit(cache=True, nogil=True)
def sync_payload_of(work, cycle, out):
    """``plan_payload`` for SYNC(cycle): the CAN frame's data bytes."""
    work[C_VALUES] = cycle
    return plan_payload(work, out, 0)


def host_plan(cls: type, node_id: int, fields: tuple[str, ...]) -> np.ndarray:
    """The work array of ``plan_frame`` / ``plan_payload`` for ``cls`` frames to
    ``node_id``; ``fields`` is the field order its ``*_of`` functions write (checked
    against the DBC, so a renamed or reordered signal fails here, not on the wire)."""
    schema = SCHEMA_BY_TYPE[cls]
    if tuple(spec.name for spec in schema.fields) != fields:
        raise ValueError(f"{schema.dbc.name}'s fields are no longer {fields}: update its *_of() functions")
    rows = []
    for spec in schema.fields:
        signal = schema.dbc.get_signal_by_name(spec.name)
        conv = signal.conversion
        if signal.byte_order != "little_endian" or signal.is_float or conv.choices:
            raise ValueError(f"{schema.dbc.name}.{spec.name} is not a plain linear integer signal")
        raw_lo, raw_hi = (-(1 << (signal.length - 1)), (1 << (signal.length - 1)) - 1) if signal.is_signed \
            else (0, (1 << signal.length) - 1)
        rows.append(_slots(C_ROW, {W_SHIFT: signal.start, W_MASK: (1 << signal.length) - 1, W_SCALE: conv.scale,
                                   W_OFFSET: conv.offset, W_LOWEST: spec.lowest, W_HIGHEST: spec.highest,
                                   W_RAW_LO: raw_lo, W_RAW_HI: raw_hi}))
    arb = arbitration_id(node_id, schema.cmd_id).to_bytes(ID_BYTES, "little")
    head = _slots(C_HEADER, {H_ID_LO: arb[0], H_ID_HI: arb[1], H_DATA_BYTES: schema.length, H_SIGNALS: len(rows)})
    values = [len(rows)] + [0.0] * len(rows)  # C_SIGNALS, then C_VALUES: one slot per signal
    return np.array(values + head + [x for row in rows for x in row], dtype=np.float64)


def command_plan(node_id: int) -> np.ndarray:
    """The work array of ``command_frame_of`` / ``command_payload_of`` for ``node_id``."""
    return host_plan(Command, node_id, ("cycle", "force"))


def sync_plan(node_id: int) -> np.ndarray:
    """The work array of ``sync_frame_of`` / ``sync_payload_of`` for ``node_id``."""
    return host_plan(Sync, node_id, ("cycle",))


class _HostFrameWriter:
    """What the writers share: the plan, the buffers, and the views a frame or data bytes are
    returned as (valid until the next call). A message's frame and data bytes have one
    length each (COBS adds exactly one byte to a short frame), so the views are made once."""

    def __init__(self, work: np.ndarray) -> None:
        self._work = work
        self._out = np.zeros(MAX_WIRE_FRAME, dtype=np.uint8)
        self._body = np.zeros(MAX_WIRE_FRAME, dtype=np.uint8)
        data_len = int(work[C_VALUES + int(work[C_SIGNALS]) + H_DATA_BYTES])
        self._frame_view = memoryview(self._out)[:ID_BYTES + data_len + 2 + 1 + 2]  # id, data, CRC; COBS; delimiters
        self._payload_view = memoryview(self._out)[:data_len]


class CommandFrameWriter(_HostFrameWriter):
    """Build the cycle's COMMAND for one node in one compiled call: a serial frame or a CAN
    frame's data bytes."""

    def __init__(self, node_id: int) -> None:
        super().__init__(command_plan(node_id))
        self._frame = entry_point(command_frame_of, (_F64, types.int64, types.float64, _U8, _I64, _U8))
        self._payload = entry_point(command_payload_of, (_F64, types.int64, types.float64, _U8))
        self.frame(0, 0.0)  # loaded from the cache now, not in a cycle
        self.payload(0, 0.0)

    def frame(self, cycle: int, force: float) -> memoryview | None:
        """The wire frame of COMMAND(cycle, force), a view valid until the next call; None
        when the library encoder must handle (and reject) the values."""
        return self._frame_view if self._frame(self._work, cycle, force, self._out, CRC_TABLE, self._body) else None

    def payload(self, cycle: int, force: float) -> memoryview | None:
        """The data bytes of COMMAND(cycle, force), as ``frame``."""
        return self._payload_view if self._payload(self._work, cycle, force, self._out) else None


class SyncFrameWriter(_HostFrameWriter):
    """Build the cycle's SYNC for one node in one compiled call, as ``CommandFrameWriter``."""

    def __init__(self, node_id: int) -> None:
        super().__init__(sync_plan(node_id))
        self._frame = entry_point(sync_frame_of, (_F64, types.int64, _U8, _I64, _U8))
        self._payload = entry_point(sync_payload_of, (_F64, types.int64, _U8))
        self.frame(0)  # loaded from the cache now, not in a cycle
        self.payload(0)

    def frame(self, cycle: int) -> memoryview | None:
        """The wire frame of SYNC(cycle), a view valid until the next call; None when the
        library encoder must handle (and reject) the value."""
        return self._frame_view if self._frame(self._work, cycle, self._out, CRC_TABLE, self._body) else None

    def payload(self, cycle: int) -> memoryview | None:
        """The data bytes of SYNC(cycle), as ``frame``."""
        return self._payload_view if self._payload(self._work, cycle, self._out) else None


_I64 = types.Array(types.int64, 1, "C")
_U8 = types.Array(types.uint8, 1, "C")
_F64 = types.Array(types.float64, 1, "C")


def entry_point(function: Any, sig: tuple) -> Any:
    """The compiled entry point of Numba ``function`` for the argument types ``sig``
    (compiled or loaded from the cache first if needed): callable from Python without
    the dispatcher's type checks, about half the cost per call (MEASURED.md). The
    control loop's kernel and estimator calls go through it too."""
    if sig not in function.overloads:
        function.compile(sig)
    return function.overloads[sig].entry_point
