"""A run as two CSV files (``rtctl export --csv``), for pandas, MATLAB's readtable,
PlotJuggler and spreadsheets.

``<stem>-telemetry.csv``: a header of ``name [unit]`` (units from the sidecar), then one
row per cycle: ``t_unix`` (the row's wall time in s, as the MCAP export dates it:
:class:`rtctl.export.Clock`) and every column, each float64 written as its repr(), which
reads back exactly (``nan`` for NaN: pandas and ``float()`` read it).

``<stem>-events.csv``: ``t_unix, cycle, kind, text`` and the kind-specific fields (from,
to, reason, cmd, arg, peer_pid, peer_uid, peer_gid, ok, reply, signal, then any other a
newer daemon writes); ``t_unix`` is the event's own, or (older runs, whose sidecar events
have none) the time of the row of its cycle.
"""

from __future__ import annotations

import csv
from typing import Any, Callable, Iterable, TextIO

import numpy as np

from .jsonout import strict_dumps

TIME_COLUMN = "t_unix"
TIME_UNIT = "s since the epoch"
EVENT_COLUMNS = ("t_unix", "cycle", "kind", "text", "from", "to", "reason", "cmd", "arg", "peer_pid", "peer_uid",
                 "peer_gid", "ok", "reply", "signal")


def header(columns: list[str], units: dict[str, str]) -> list[str]:
    """The telemetry CSV's header: ``name [unit]`` (``name`` alone where the unit is unknown)."""
    return [f"{TIME_COLUMN} [{TIME_UNIT}]"] + [f"{c} [{units[c]}]" if units.get(c) else c for c in columns]


def _flat(event: dict[str, Any]) -> dict[str, Any]:
    """An event's fields one level deep: ``peer`` as peer_pid, peer_uid, peer_gid."""
    out: dict[str, Any] = {}
    for key, value in event.items():
        if isinstance(value, dict):
            out.update((f"{key}_{k}", v) for k, v in value.items())
        else:
            out[key] = value
    return out


def _cell(value: Any) -> str:
    if value is None:
        return ""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (int, float, str)):
        return repr(value) if isinstance(value, float) else str(value)
    return strict_dumps(value, default=str)


def write_telemetry(f: TextIO, columns: list[str], units: dict[str, str],
                    blocks: Iterable[tuple[np.ndarray, np.ndarray, Any]], advance: Callable[[int], Any]) -> None:
    """The telemetry CSV to the text file ``f``: the header, then each block's rows with
    their wall times (ns, written in s); ``advance(n)`` after each block."""
    writer = csv.writer(f, lineterminator="\n")
    writer.writerow(header(columns, units))
    for block, times, _ in blocks:
        writer.writerows([t, *row] for t, row in zip((times / 1e9).tolist(), block.tolist()))
        advance(len(block))


def write_events(f: TextIO, events: list[dict[str, Any]], event_ns: list[int | None]) -> None:
    """The events CSV to the text file ``f``; ``t_unix`` from ``event_ns`` where an event has none."""
    rows = [_flat(e) for e in events]
    extra = [k for row in rows for k in row if k not in EVENT_COLUMNS]
    names = list(EVENT_COLUMNS) + list(dict.fromkeys(extra))
    writer = csv.writer(f, lineterminator="\n")
    writer.writerow(names)
    for row, ns in zip(rows, event_ns):
        if row.get("t_unix") is None and ns is not None:
            row["t_unix"] = ns / 1e9
        writer.writerow([_cell(row.get(name)) for name in names])
