"""Follow a run directory while the daemon writes it: new rows, new events, the next run.

The follower only reads files (docs/telemetry.md): the open segment's ``.f64`` is read
from where it left off, whole rows only (the writer may be half-way through one); when
a later segment exists the daemon has rotated, and the current one is complete on disk,
so it is read to its end and the next one taken up. The first rotation renames
``telemetry.*`` to ``telemetry-000000.*``: both are segment 0 here. ``events.jsonl`` is
read a whole line at a time the same way. Following ``<root>/latest`` (or the root
itself), a link that points elsewhere is a new run (the daemon restarted): the old
one's last rows are read, then the new one is followed from its first row.

Nothing is mapped and no file is held open between polls, so the follower holds no
segment the operator deletes and costs the daemon nothing. :meth:`RunFollower.poll`
never blocks: it returns what is on disk now, at most ``max_rows`` rows a call.
"""

from __future__ import annotations

import json
import os
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Union

import numpy as np

from ..runtime.telemetry_files import ITEM, STEM, file_of, segment_stems

EVENTS_FILE = "events.jsonl"
SUMMARY_FILE = "summary.json"
EVENT_LINE_LIMIT = 1 << 20      # a line longer than this is not an event: skipped, counted
EVENTS_BACKFILL_BYTES = 1 << 20  # attaching to a long run: only the newest MiB of its events

_SEGMENT = re.compile(re.escape(STEM) + r"(?:-(\d{6,}))?")


@dataclass
class RunStarted:
    """A run is followed from here: its directory and its sidecar's meta (columns, units,
    plant, rate_hz, controller, input_limit, ...)."""

    run: Path
    meta: dict[str, Any]


@dataclass
class Rows:
    """Rows in cycle order: an (n, len(columns)) float64 array."""

    columns: list[str]
    data: np.ndarray


@dataclass
class Event:
    """One line of ``events.jsonl`` as written (``t_unix``, ``cycle``, ``kind``, ``text``, ...)."""

    record: dict[str, Any]


@dataclass
class RunEnded:
    """The daemon stopped this run (its ``summary.json`` is there) and every row was read;
    ``fault`` is the run's fault from the last sidecar (None if it ended cleanly)."""

    run: Path
    fault: dict[str, Any] | None = None
    summary: dict[str, Any] = field(default_factory=dict)


Update = Union[RunStarted, Rows, Event, RunEnded]


def segment_index(stem: Path) -> int:
    """A segment's index from its stem: ``telemetry`` (a run that never rotated) is 0, as is
    ``telemetry-000000`` it becomes at the first rotation."""
    match = _SEGMENT.fullmatch(stem.name)
    if match is None:
        raise ValueError(f"{stem} is not a telemetry segment")
    return int(match.group(1) or 0)


def _read_json(path: Path) -> dict[str, Any] | None:
    try:
        value = json.loads(path.read_text())
    except (OSError, ValueError):
        return None  # not there yet, or being replaced (the writer renames a whole one in)
    return value if isinstance(value, dict) else None


class RunFollower:
    """Tails a run directory (``run``), or the newest run of a telemetry root (``<root>``
    or ``<root>/latest``: then each new run the daemon starts is followed too).

    ``backfill_rows``: when attaching to a run that already has rows, start this many rows
    before its end (None: from its first row). A run that starts while it is followed is
    always read from its first row."""

    def __init__(self, path: str | Path, *, backfill_rows: int | None = None, max_rows: int = 50_000) -> None:
        if max_rows < 1:
            raise ValueError(f"max_rows must be at least 1, got {max_rows}")
        path = Path(path)
        if path.name != "latest" and (path / "latest").is_symlink():
            path = path / "latest"  # a telemetry root: its newest run
        self.path = path
        self.follows_latest = path.name == "latest"
        self.backfill_rows = backfill_rows
        self.max_rows = max_rows
        self.run: Path | None = None
        self.meta: dict[str, Any] = {}
        self.columns: list[str] = []
        self.ended = False
        self.malformed_events = 0  # lines of events.jsonl that were not a JSON object
        self._segment = 0       # the segment being read
        self._row = 0           # rows of it read
        self._events_at = 0     # bytes of events.jsonl read
        self._skip_partial_event = False  # attached mid-file: the first line read is a tail
        self._first_run = True

    # -- which run -----------------------------------------------------------------------
    def _target(self) -> Path | None:
        """The run directory to follow now (None: no run yet)."""
        if not self.follows_latest:
            return self.path.resolve() if self.path.is_dir() else None
        try:
            target = self.path.parent / os.readlink(self.path)
        except OSError:
            return self.path if self.path.is_dir() and not self.path.is_symlink() else None
        return target.resolve() if target.is_dir() else None

    def _start(self, run: Path) -> RunStarted | None:
        """Take up ``run`` once its first sidecar is readable (columns known)."""
        stems = segment_stems(run)
        if not stems:
            return None
        meta = _read_json(file_of(stems[0], ".json")) or _read_json(file_of(stems[-1], ".json"))
        if meta is None or not isinstance(meta.get("columns"), list):
            return None
        self.run, self.meta, self.columns, self.ended = run, meta, list(meta["columns"]), False
        self._segment, self._row, self._events_at = segment_index(stems[0]), 0, 0
        if self._first_run:
            self._backfill(run, stems)
        self._first_run = False
        return RunStarted(run, meta)

    def _backfill(self, run: Path, stems: list[Path]) -> None:
        """Attaching to a run in progress: start ``backfill_rows`` before its end, and read
        only the newest part of a long event log."""
        events = run / EVENTS_FILE
        try:
            size = events.stat().st_size
        except OSError:
            size = 0
        if size > EVENTS_BACKFILL_BYTES:
            self._events_at = size - EVENTS_BACKFILL_BYTES  # the partial line there is skipped below
            self._skip_partial_event = True
        if self.backfill_rows is None:
            return
        want = self.backfill_rows
        for stem in reversed(stems):
            rows = self._rows_on_disk(stem)
            if rows >= want:
                self._segment, self._row = segment_index(stem), rows - want
                return
            want -= rows
            self._segment, self._row = segment_index(stem), 0

    # -- rows ------------------------------------------------------------------------------
    def _rows_on_disk(self, stem: Path) -> int:
        try:
            return os.stat(file_of(stem, ".f64")).st_size // (ITEM * len(self.columns))
        except OSError:
            return 0

    def _read_rows(self, stem: Path, start: int, count: int) -> np.ndarray:
        """``count`` whole rows of ``stem``'s ``.f64`` from row ``start`` (fewer if it is shorter)."""
        width = len(self.columns)
        with open(file_of(stem, ".f64"), "rb") as f:
            f.seek(start * ITEM * width)
            data = f.read(count * ITEM * width)
        whole = len(data) // (ITEM * width)
        return np.frombuffer(data[:whole * ITEM * width], dtype="<f8").reshape(whole, width)

    def _poll_rows(self, out: list[Update]) -> None:
        budget = self.max_rows
        while budget > 0:
            stems = {segment_index(s): s for s in segment_stems(self.run)}
            later = sorted(i for i in stems if i > self._segment)
            stem = stems.get(self._segment)
            if stem is None:
                if not later:
                    return  # its file not there yet
                # a segment deleted by the operator: take up the next one there is
                self._segment, self._row = later[0], 0
                continue
            try:
                have = self._rows_on_disk(stem)
                if have > self._row:
                    block = self._read_rows(stem, self._row, min(have - self._row, budget))
                else:
                    block = np.empty((0, len(self.columns)))
            except FileNotFoundError:
                return  # renamed between the listing and the read: next poll
            if len(block):
                out.append(Rows(self.columns, block))
                self._row += len(block)
                budget -= len(block)
                continue
            if not later:
                return  # the open segment, read to its last whole row
            # a later segment exists: this one was closed complete before it was opened
            self._segment, self._row = later[0], 0

    # -- events ----------------------------------------------------------------------------
    def _poll_events(self, out: list[Update]) -> None:
        path = self.run / EVENTS_FILE
        try:
            with open(path, "rb") as f:
                f.seek(self._events_at)
                data = f.read(EVENT_LINE_LIMIT * 4)
        except OSError:
            return  # no event log (an older daemon): the rows alone
        end = data.rfind(b"\n")
        if end < 0:
            if len(data) >= EVENT_LINE_LIMIT:  # a line no event is: skip it
                self._events_at += len(data)
                self.malformed_events += 1
            return
        lines = data[:end].split(b"\n")
        self._events_at += end + 1
        if self._skip_partial_event:
            lines, self._skip_partial_event = lines[1:], False
        for line in lines:
            if not line.strip():
                continue
            try:
                record = json.loads(line)
            except ValueError:
                self.malformed_events += 1
                continue
            if isinstance(record, dict):
                out.append(Event(record))
            else:
                self.malformed_events += 1

    # -- the end ---------------------------------------------------------------------------
    def _poll_end(self, out: list[Update]) -> None:
        summary = _read_json(self.run / SUMMARY_FILE)
        if summary is None:
            return
        stems = segment_stems(self.run)
        if not stems or segment_index(stems[-1]) != self._segment or self._rows_on_disk(stems[-1]) > self._row:
            return  # rows still to read
        meta = _read_json(file_of(stems[-1], ".json")) or {}
        self.ended = True
        out.append(RunEnded(self.run, meta.get("fault"), summary))

    # -- the poll ----------------------------------------------------------------------------
    def poll(self) -> list[Update]:
        """What was written since the last call, in order: a new run's start, its rows
        and events, its end. Never blocks; empty when nothing is new."""
        out: list[Update] = []
        target = self._target()
        if self.run is not None and target is not None and target != self.run:
            if not self.ended:  # the daemon restarted: the old run's last rows first
                self._poll_events(out)
                self._poll_rows(out)
                out.append(RunEnded(self.run, None, _read_json(self.run / SUMMARY_FILE) or {}))
            self.run = None
        if self.run is None:
            if target is None:
                return out
            started = self._start(target)
            if started is None:
                return out
            out.append(started)
        if self.ended:
            self._poll_events(out)  # the daemon's last lines may follow its summary
            return out
        # events first: one is written as it happens, rows every 50 ms, so an event (the
        # deadline clock's start, a mode) comes before the rows it is about
        self._poll_events(out)
        self._poll_rows(out)
        self._poll_end(out)
        return out
