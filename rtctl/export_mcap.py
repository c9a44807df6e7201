"""A run as one MCAP file that Foxglove and PlotJuggler open (``rtctl export --mcap``).

Channels, JSON-encoded, each with a ``jsonschema`` schema:

- ``/rtctl/telemetry``: one message per row, every column a number; log_time and
  publish_time the row's wall time (:class:`rtctl.export.Clock`). JSON has no NaN or
  infinity, so a non-finite value (no SENSOR, no estimate, lateness in lockstep) is left
  out of its row's message: the plot has a gap there, as it has a NaN in numpy.
- ``/rtctl/events``: every event (events.jsonl, or the sidecar's in older runs) at its time.

Metadata records (string maps): ``rtctl.run`` (the sidecar's meta, the run's extent, the
time base), ``rtctl.units`` (each column's unit), ``rtctl.provenance`` (provenance.json,
nested values as JSON text); the files provenance.json lists are attached.
"""

from __future__ import annotations

import bisect
from typing import Any, BinaryIO, Callable

import numpy as np
from mcap.writer import CompressionType, Writer

from .jsonout import strict_dumps

TELEMETRY_TOPIC = "/rtctl/telemetry"
EVENTS_TOPIC = "/rtctl/events"
# the sidecar keys that describe one segment, not the run
SEGMENT_KEYS = ("columns", "units", "events", "segment", "first_row", "rows", "first_cycle", "last_cycle", "closed")
CHUNK_BYTES = 4 << 20  # uncompressed bytes per MCAP chunk: fewer chunk indexes held for a long run
PROFILE = ""
LIBRARY = "rtctl export"

# the event fields docs/telemetry.md names, with their JSON Schema types; Foxglove reads a
# schema's properties for its message paths and takes one type a field
EVENT_FIELDS: dict[str, dict[str, Any]] = {
    "t_unix": {"type": "number", "description": "s since the epoch"},
    "cycle": {"type": "integer", "description": "the loop's cycle when it happened"},
    "kind": {"type": "string", "description": "note, mode, fault, command, signal or clock"},
    "text": {"type": "string"},
    "from": {"type": "string", "description": "mode: the mode left"},
    "to": {"type": "string", "description": "mode: the mode entered"},
    "reason": {"type": "string", "description": "fault: why it tripped"},
    "cmd": {"type": "string", "description": "command: the operator's command"},
    "arg": {"type": "string", "description": "command: its argument (a number or list as its JSON text)"},
    "peer": {"type": "object", "description": "command: the client (absent when unknown)",
             "properties": {k: {"type": "integer"} for k in ("pid", "uid", "gid")}},
    "ok": {"type": "boolean", "description": "command: carried out"},
    "reply": {"type": "string", "description": "command: the daemon's answer"},
    "signal": {"type": "string", "description": "signal: its name"},
    "start_unix_ns": {"type": "integer", "description": "clock: wall-clock ns of the arming's first deadline"},
}


def telemetry_schema(columns: list[str], units: dict[str, str]) -> dict[str, Any]:
    """The telemetry channel's JSON Schema: one number property per column, its unit as
    the description."""
    return {"title": "rtctl.Telemetry", "type": "object",
            "description": "one control cycle; a non-finite value (NaN) is left out of its row",
            "properties": {c: {"type": "number", "description": units.get(c, "")} for c in columns},
            "required": ["cycle"], "additionalProperties": False}


def events_schema() -> dict[str, Any]:
    return {"title": "rtctl.Event", "type": "object", "description": "a daemon event (docs/telemetry.md)",
            "properties": EVENT_FIELDS, "required": ["cycle", "kind", "text"]}


class RowJson:
    """Rows as JSON objects, repr() of each float64 (which reads back exactly); the
    non-finite values left out. Rows are grouped by which values are finite, one format
    string per group, so a block costs one %-format a row."""

    def __init__(self, columns: list[str]) -> None:
        self.keys = [strict_dumps(c) for c in columns]
        self.formats: dict[bytes, str] = {}

    def _format(self, finite: np.ndarray) -> str:
        key = np.packbits(finite).tobytes()
        if key not in self.formats:
            self.formats[key] = "{" + ",".join(f"{k}:%r" for k, ok in zip(self.keys, finite) if ok) + "}"
        return self.formats[key]

    def __call__(self, block: np.ndarray) -> list[bytes]:
        finite = np.isfinite(block)
        out: list[bytes] = [b""] * len(block)
        patterns, which = np.unique(finite, axis=0, return_inverse=True)
        which = which.reshape(-1)
        for p, pattern in enumerate(patterns):
            rows = np.flatnonzero(which == p)
            fmt = self._format(pattern)
            values = block[np.ix_(rows, np.flatnonzero(pattern))].tolist()
            for r, v in zip(rows.tolist(), values):
                out[r] = (fmt % tuple(v)).encode()
        return out


def event_message(event: dict[str, Any], t_ns: int) -> bytes:
    """An event as its message: null fields left out, a non-text ``arg`` as its JSON text,
    ``t_unix`` its own or (older runs) the time its cycle was recorded."""
    message = {k: v for k, v in event.items() if v is not None}
    message["t_unix"] = event["t_unix"] if event["t_unix"] is not None else t_ns / 1e9
    if "arg" in message and not isinstance(message["arg"], str):
        message["arg"] = strict_dumps(message["arg"])
    return strict_dumps(message).encode()


def _text(value: Any) -> str:
    return value if isinstance(value, str) else strict_dumps(value, default=str)


def metadata(run: Any, rows: int, time_base: str) -> dict[str, dict[str, str]]:
    """The metadata records: the run (its sidecar meta and extent), the units, the provenance."""
    meta = {k: _text(v) for k, v in run.meta.items() if k not in SEGMENT_KEYS}
    meta.update(run=run.name, segments=_text([stem.name for stem in run.stems]), rows=str(rows),
                columns=_text(run.columns), events_source=run.events_source, time_base=time_base or "no rows")
    records = {"rtctl.run": meta, "rtctl.units": dict(run.units)}
    if run.provenance is not None:
        records["rtctl.provenance"] = {str(k): _text(v) for k, v in run.provenance.items()}
    return records


def write_mcap(f: BinaryIO, run: Any, timeline: Any, attachments: list[tuple[str, bytes, int]],
               advance: Callable[[int], Any]) -> int:
    """Write the run to the binary file ``f``: ``run`` as :class:`rtctl.export.Run` gives it,
    ``timeline`` its rows and times (:class:`rtctl.export.Timeline`), ``attachments``
    (name, bytes, mtime ns); ``advance(n)`` after each block. The rows written."""
    pending = sorted((ns, i) for i, ns in enumerate(timeline.event_ns) if ns is not None)
    to_json = RowJson(run.columns)
    writer = Writer(f, chunk_size=CHUNK_BYTES, compression=CompressionType.ZSTD)
    writer.start(profile=PROFILE, library=LIBRARY)
    telemetry = writer.register_channel(TELEMETRY_TOPIC, "json", writer.register_schema(
        "rtctl.Telemetry", "jsonschema", strict_dumps(telemetry_schema(run.columns, run.units)).encode()))
    event_channel = writer.register_channel(EVENTS_TOPIC, "json", writer.register_schema(
        "rtctl.Event", "jsonschema", strict_dumps(events_schema()).encode()))

    def emit_events(until_ns: int | None) -> None:
        while pending and (until_ns is None or pending[0][0] <= until_ns):
            ns, i = pending.pop(0)
            writer.add_message(event_channel, log_time=ns, publish_time=ns,
                               data=event_message(run.events[i], ns), sequence=i)

    rows = 0
    for block, times, timed in timeline.blocks():
        for i in timed:
            bisect.insort(pending, (timeline.event_ns[i], i))
        for r, (data, ns) in enumerate(zip(to_json(block), times.tolist())):
            if pending and pending[0][0] <= ns:
                emit_events(ns)  # the events up to this row, before it
            writer.add_message(telemetry, log_time=ns, publish_time=ns, data=data, sequence=rows + r)
        rows += len(block)
        advance(len(block))
    for i in timeline.late:
        bisect.insort(pending, (timeline.event_ns[i], i))
    emit_events(None)
    for name, data in metadata(run, rows, run.time_base).items():
        writer.add_metadata(name, data)
    for name, data, mtime_ns in attachments:
        writer.add_attachment(create_time=mtime_ns, log_time=0, name=name,
                              media_type="application/toml" if name.endswith(".toml") else "application/octet-stream",
                              data=data)
    writer.finish()
    return rows
