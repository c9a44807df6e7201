"""Where a run's rows, modes, events and faults go on ``rtctl plot``'s time axis.

A run is one or more *parts*, one per arming: the loop's cycle counter runs on across
them, but each arming restarts the deadline clock (``deadline_ns`` is relative to that
``run()``'s start), and the loop writes no rows while it idles (IDLE, STOPPED, FAULT).
The axis is the cycling time ``(cycle - first cycle) / rate``, never backwards; after
every part the loop left, a gap of fixed width (not to scale: nothing was recorded)
holds what happened while it idled (the stop, the fault, the reset), coloured by mode.

Pass one over the run (:func:`scan`) reads three columns a segment at a time and keeps
only the parts and the mode changes, so its memory does not grow with the run.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from .runtime.modes import Mode
from .runtime.telemetry_files import load

SCAN_COLUMNS = ("cycle", "deadline_ns", "mode")
_FAULT_EVENT = re.compile(r"FAULT at cycle (\d+): ?(.*)")


@dataclass
class Part:
    """One arming's rows: global row and cycle ranges (inclusive), and its axis offset."""

    first_row: int
    first_cycle: int
    last_row: int = -1
    last_cycle: int = -1
    offset: float = 0.0  # seconds the gaps before it add to the axis


@dataclass
class ModeSpan:
    """A stretch of one mode on the axis, [start, end) in seconds; ``idle`` in a gap."""

    start: float
    end: float
    mode: Mode
    idle: bool = False


@dataclass
class Mark:
    """An event or a fault, placed on the axis."""

    x: float
    text: str
    cycle: int
    in_gap: bool = False


@dataclass
class Layout:
    """The run's axis: its parts, modes, gaps, events and faults."""

    rate_hz: float
    cycle0: int
    rows: int
    parts: list[Part]
    gap_s: float = 0.0
    modes: list[ModeSpan] = field(default_factory=list)
    gaps: list[tuple[float, float, str]] = field(default_factory=list)  # (start, end, label)
    events: list[Mark] = field(default_factory=list)
    faults: list[Mark] = field(default_factory=list)

    @property
    def end(self) -> float:
        """The axis' right end: the last part's last row, and the gap after it if any."""
        last = self.parts[-1]
        x = self.x_of_cycle(last.last_cycle) + 1.0 / self.rate_hz
        return max([x] + [g[1] for g in self.gaps])

    def x_of_cycle(self, cycle: float, part: int | None = None) -> float:
        """The axis position of ``cycle`` in ``part`` (by default the last part starting at or before it)."""
        if part is None:
            firsts = [p.first_cycle for p in self.parts]
            part = max(int(np.searchsorted(firsts, cycle, side="right")) - 1, 0)
        return (cycle - self.cycle0) / self.rate_hz + self.parts[part].offset

    def x_of_rows(self, first_row: int, cycles: np.ndarray) -> np.ndarray:
        """Axis positions of consecutive rows starting at global row ``first_row``."""
        rows = first_row + np.arange(len(cycles))
        firsts = np.array([p.first_row for p in self.parts])
        offsets = np.array([p.offset for p in self.parts])
        which = np.searchsorted(firsts, rows, side="right") - 1
        return (cycles - self.cycle0) / self.rate_hz + offsets[np.maximum(which, 0)]

    def cycling_time(self, x: float) -> float | None:
        """The inverse of the axis: cycling seconds at ``x``, None inside a gap."""
        for start, end, _ in self.gaps:
            if start < x < end:
                return None
        before = [p for p in self.parts if self.x_of_cycle(p.first_cycle, self.parts.index(p)) <= x + 1e-12]
        return x - (before[-1].offset if before else 0.0)


def rate_of(meta: Mapping[str, Any], first: Mapping[str, np.ndarray]) -> float:
    """The loop's rate: the sidecar's ``rate_hz``, else the median deadline step of the first rows."""
    rate = meta.get("rate_hz")
    if isinstance(rate, (int, float)) and rate > 0:
        return float(rate)
    steps = np.diff(first["deadline_ns"])
    steps = steps[steps > 0]
    return 1e9 / float(np.median(steps)) if len(steps) else 1000.0


def scan(stems: Sequence[Path], meta: Mapping[str, Any]) -> Layout:
    """Pass one: the parts and the mode changes of the run in ``stems`` (oldest first), a
    segment at a time. A part starts where the deadline clock restarts, the mode enters
    ARMED from another, or the events say ``armed`` (a stop and an arm taken at one cycle
    boundary keep the loop cycling: only the events tell); a jump in cycles (a deleted
    segment) is left on the axis."""
    armed = np.array(sorted({int(e["cycle"]) for e in _events_of(meta) if e.get("text") == "armed"}), dtype=float)
    parts: list[Part] = []
    changes: list[tuple[int, int, Mode]] = []  # (global row, cycle, mode) where the mode changes
    prev_deadline, prev_mode, row0, rate = math.inf, None, 0, None
    last_cycle = 0
    for stem in stems:
        seg = load(stem, columns=SCAN_COLUMNS)
        n = len(seg["cycle"])
        if not n:
            continue
        if rate is None:
            rate = rate_of(meta, seg)
        cycle, deadline, mode = seg["cycle"], seg["deadline_ns"], seg["mode"].astype(np.int64)
        before_d = np.concatenate(([prev_deadline], deadline[:-1]))
        before_m = np.concatenate(([-1 if prev_mode is None else prev_mode], mode[:-1]))
        starts = (deadline <= before_d) | ((mode == Mode.ARMED) & (before_m != Mode.ARMED)) | np.isin(cycle, armed)
        if not parts:
            starts[0] = True
        for i in np.flatnonzero(starts):
            if parts:
                parts[-1].last_row, parts[-1].last_cycle = row0 + int(i) - 1, int(cycle[i - 1]) if i else last_cycle
            parts.append(Part(row0 + int(i), int(cycle[i])))
        for i in np.flatnonzero((mode != before_m) | starts):
            changes.append((row0 + int(i), int(cycle[i]), Mode(int(mode[i]))))
        prev_deadline, prev_mode, last_cycle = float(deadline[-1]), int(mode[-1]), int(cycle[-1])
        row0 += n
    if not parts:
        raise ValueError("the log has no cycles")
    parts[-1].last_row, parts[-1].last_cycle = row0 - 1, last_cycle
    layout = Layout(rate_hz=float(rate), cycle0=parts[0].first_cycle, rows=row0, parts=parts)
    _place(layout, changes, meta)
    return layout


def nice(value: float) -> float:
    """``value`` rounded up to 1, 2 or 5 times a power of ten."""
    if value <= 0:
        return 1.0
    power = 10.0 ** math.floor(math.log10(value))
    return next(m * power for m in (1.0, 2.0, 5.0, 10.0) if m * power >= value * (1 - 1e-9))


# operator commands whose mode change is an event of its own (drawn once, not twice)
_SHOWN_BY_THEIR_MODE = frozenset({"arm", "start", "stop", "estop", "reset", "encoders"})


def _events_of(meta: Mapping[str, Any]) -> list[dict[str, Any]]:
    """The events worth a mark: not the deadline clock's starts, nor a command carried out
    whose mode change is marked already (a set point, a refusal stay)."""
    events = meta.get("events")
    return [e for e in (events if isinstance(events, list) else [])
            if isinstance(e, dict) and isinstance(e.get("cycle"), (int, float)) and e.get("kind") != "clock"
            and not (e.get("kind") == "command" and e.get("ok") and e.get("cmd") in _SHOWN_BY_THEIR_MODE)]


def _gap_mode(text: str, mode: Mode) -> Mode:
    """The loop's mode after an event it logged while not cycling."""
    if text.startswith("FAULT"):
        return Mode.FAULT
    if text == "reset":
        return Mode.IDLE
    if text == "stopped":
        return mode if mode == Mode.FAULT else Mode.STOPPED
    return mode


def _clock_s(text: Any) -> int | None:
    try:
        h, m, s = (int(v) for v in str(text).split(":"))
    except ValueError:
        return None
    return h * 3600 + m * 60 + s


def _place(layout: Layout, changes: list[tuple[int, int, Mode]], meta: Mapping[str, Any]) -> None:
    """Offsets of the parts, the gaps (each with the events in it), the mode spans, the
    events and the faults."""
    parts, rate = layout.parts, layout.rate_hz
    events = _events_of(meta)
    # which part (or the gap after which part) each event belongs to, in order
    owner: list[tuple[int, bool]] = []  # (part index, in the gap after it); -1: before the first arming
    p = -1
    for e in events:
        c, text = int(e["cycle"]), str(e.get("text", ""))
        while p + 1 < len(parts) and (c > parts[p + 1].first_cycle
                                       or (c == parts[p + 1].first_cycle and text == "armed")):
            p += 1
        owner.append((p, p >= 0 and c > parts[p].last_cycle))
    gap_after = [i < len(parts) - 1 or any(o == (i, True) for o in owner) for i in range(len(parts))]
    span = (parts[-1].last_cycle + 1 - parts[0].first_cycle) / rate
    n_gaps = sum(gap_after)
    layout.gap_s = nice(span * min(0.06, 0.3 / n_gaps)) if n_gaps else 0.0
    for i in range(1, len(parts)):
        parts[i].offset = parts[i - 1].offset + (layout.gap_s if gap_after[i - 1] else 0.0)
    # cycling mode spans
    for j, (row, cycle, mode) in enumerate(changes):
        part = max(i for i, pt in enumerate(parts) if pt.first_row <= row)
        nxt = changes[j + 1] if j + 1 < len(changes) else None
        end_cycle = nxt[1] if nxt is not None and nxt[0] <= parts[part].last_row else parts[part].last_cycle + 1
        layout.modes.append(ModeSpan(layout.x_of_cycle(cycle, part), layout.x_of_cycle(end_cycle, part), mode))
    # gaps: their events spread evenly, their modes from those events
    last_mode = {}
    for row, _, mode in changes:
        last_mode[max(i for i, pt in enumerate(parts) if pt.first_row <= row)] = mode
    for i, pt in enumerate(parts):
        if not gap_after[i]:
            continue
        start = layout.x_of_cycle(pt.last_cycle + 1, i)
        end = start + layout.gap_s
        inside = [k for k, o in enumerate(owner) if o == (i, True)]
        mode = Mode.FAULT if last_mode.get(i) == Mode.FAULT else Mode.STOPPED
        at, shown = start, None
        for n, k in enumerate(inside):
            x = start + (n + 1) / (len(inside) + 1) * layout.gap_s
            text = str(events[k].get("text", ""))
            mode = _gap_mode(text, mode)
            if shown is None:
                shown = mode  # the event that ended the part sets the gap's first mode
            elif mode != shown:
                layout.modes.append(ModeSpan(at, x, shown, idle=True))
                at, shown = x, mode
            layout.events.append(Mark(x, text, int(events[k]["cycle"]), in_gap=True))
        layout.modes.append(ModeSpan(at, end, mode if shown is None else shown, idle=True))
        layout.gaps.append((start, end, _idle_label(events, inside, i, owner)))
    for k, (p, in_gap) in enumerate(owner):
        if p >= 0 and not in_gap:
            e = events[k]
            layout.events.append(Mark(layout.x_of_cycle(int(e["cycle"]), p), str(e.get("text", "")), int(e["cycle"])))
    layout.events.sort(key=lambda m: m.x)
    _place_faults(layout, meta, changes)


def _idle_label(events: list[dict[str, Any]], inside: list[int], i: int, owner: list[tuple[int, bool]]) -> str:
    """The gap's label: how long the loop idled, by the events' wall clock (to a second)."""
    after = [k for k, o in enumerate(owner) if o[0] == i + 1 and not o[1]]
    if not inside:
        return "not cycling"
    t0 = _clock_s(events[inside[0]].get("time"))
    t1 = _clock_s(events[after[0]].get("time")) if after else _clock_s(events[inside[-1]].get("time"))
    if t0 is None or t1 is None:
        return "not cycling"
    idle = (t1 - t0) % 86400
    return f"not cycling, {idle} s" if idle else "not cycling, < 1 s"


def _place_faults(layout: Layout, meta: Mapping[str, Any], changes: list[tuple[int, int, Mode]]) -> None:
    """Every fault of the run with its reason: the sidecar's ``faults`` (else ``fault``),
    at the event that logged it or its cycle; else each stretch of FAULT rows, unnamed."""
    history = meta.get("faults") if isinstance(meta.get("faults"), list) else []
    if not history and isinstance(meta.get("fault"), dict):
        history = [meta["fault"]]
    logged = {}
    for mark in layout.events:
        m = _FAULT_EVENT.match(mark.text)
        if m:
            logged.setdefault(int(m.group(1)), mark)
    fault_rows = [(row, cycle) for row, cycle, mode in changes if mode == Mode.FAULT]
    for fault in history:
        if not isinstance(fault, dict) or not isinstance(fault.get("cycle"), (int, float)):
            continue
        cycle = int(fault["cycle"])
        reason = str(fault.get("reason") or "")
        rows = [c for _, c in fault_rows if abs(c - cycle) <= 1]
        if rows:
            x = layout.x_of_cycle(rows[0])
        elif cycle in logged:
            x = logged[cycle].x
        else:
            x = layout.x_of_cycle(min(max(cycle, layout.cycle0), layout.parts[-1].last_cycle))
        layout.faults.append(Mark(x, reason, cycle, in_gap=cycle in logged and not rows))
    if not history:
        for _, cycle in fault_rows:
            layout.faults.append(Mark(layout.x_of_cycle(cycle), "", cycle))
    layout.events = [e for e in layout.events if not _FAULT_EVENT.match(e.text)]  # the fault marks say it
