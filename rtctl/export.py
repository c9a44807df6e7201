"""``rtctl export RUN --mcap|--csv|--mat``: a run directory in the lab's own tools.

A run (docs/telemetry.md) is read a chunk of rows at a time, segment after segment, so a
week-long run exports in the memory of one chunk; each output is written under a
temporary name and renamed when complete, so a failed export leaves no half file under
the final name. This module finds the run, its rows, events and provenance, gives every row and event
its wall-clock time (:class:`Clock`, :class:`EventTimes`, :class:`Timeline`) and owns
every file; the format writers below it (:mod:`rtctl.export_mcap`, :mod:`rtctl.export_csv`)
only turn what they are handed into bytes.
"""

from __future__ import annotations

import contextlib
import json
import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator

import numpy as np

from .runtime import telemetry_files as tf
from .runtime.column_export import export_columns

FORMATS = ("mcap", "csv", "mat")
CHUNK_ROWS = tf.READ_CHUNK_ROWS  # rows read (and formatted) at a time
PROGRESS_MIN_ROWS = 200_000  # a progress bar on stderr for exports longer than this (200 s at 1 kHz)
EVENTS_FILE = "events.jsonl"
PROVENANCE_FILE = "provenance.json"


class ExportError(Exception):
    """An export that cannot be done; the message names the path and the problem."""


@dataclass
class Run:
    """What an export reads: the segments in cycle order and the run's records."""

    path: Path                     # the run directory, or the one segment's stem
    name: str                      # what outputs are named after
    stems: list[Path]
    columns: list[str]
    units: dict[str, str]
    meta: dict[str, Any]           # the newest sidecar (events, fault at the stop)
    rows: int
    events: list[dict[str, Any]]   # each with "cycle" and, where known, "t_unix"
    events_source: str             # "events.jsonl", "sidecar" or "none"
    provenance: dict[str, Any] | None
    start_ns: int | None           # the sidecar's start_unix_ns
    clock_starts: list[tuple[int, int]]  # (cycle, wall-clock ns of its first deadline) of each arming known
    rate_hz: float
    time_base: str = ""            # how the rows' wall times were found (set by Clock)
    sources: list[Any] = field(default_factory=list, repr=False)


def _read_json(path: Path) -> Any:
    try:
        return json.loads(path.read_text())
    except OSError as exc:
        raise ExportError(f"{path}: cannot read it: {exc.strerror or exc}") from None
    except ValueError as exc:
        raise ExportError(f"{path}: not JSON ({exc})") from None


def read_events_jsonl(path: Path) -> list[dict[str, Any]]:
    """The events of ``events.jsonl``, in file order. A last line without its newline that
    does not parse is one being written (the daemon appends as events happen): left out."""
    try:
        lines = path.read_bytes().split(b"\n")
    except OSError as exc:
        raise ExportError(f"{path}: cannot read it: {exc.strerror or exc}") from None
    events = []
    for number, line in enumerate(lines, 1):
        if not line.strip():
            continue
        try:
            event = json.loads(line)
        except ValueError as exc:
            if number == len(lines):
                break
            raise ExportError(f"{path}: line {number} is not JSON ({exc})") from None
        events.append(_checked_event(event, f"{path}: line {number}"))
    return events


def _is_number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def _checked_event(event: Any, where: str) -> dict[str, Any]:
    if not isinstance(event, dict) or not isinstance(event.get("cycle"), (int, float)) \
            or isinstance(event.get("cycle"), bool):
        raise ExportError(f"{where}: not an event (an object with a cycle number)")
    t = event.get("t_unix")
    if t is not None and (isinstance(t, bool) or not isinstance(t, (int, float))):
        raise ExportError(f"{where}: t_unix is {t!r}, not a number of seconds")
    out = {"t_unix": t, "cycle": int(event["cycle"]), "kind": str(event.get("kind") or "note"),
           "text": str(event.get("text", ""))}
    out.update((k, v) for k, v in event.items() if k not in out and k != "time")
    return out


def _open_source(stem: Path) -> Any:
    try:
        return tf._source(stem)  # the reader load() uses: a .npz by offset, else the raw rows
    except FileNotFoundError as exc:
        raise ExportError(f"{stem}: segment unreadable: {exc.filename or stem} is missing") from None
    except (OSError, ValueError, KeyError) as exc:
        raise ExportError(f"{stem}: segment unreadable: {exc}") from None


def _cycle_window(stem: Path) -> tuple[int | None, int | None]:
    """The cycles whose events belong to one segment of a rotated run: from its first
    cycle (any before it, for the first) to the next segment's first (any after, for the last)."""
    stems = tf.segment_stems(stem.parent)
    if stem not in stems or len(stems) == 1:
        return None, None
    i = stems.index(stem)
    first = None if i == 0 else tf.load_meta(stem).get("first_cycle")
    after = None if i == len(stems) - 1 else tf.load_meta(stems[i + 1]).get("first_cycle")
    return first, after


def open_run(path: Path) -> Run:
    """The run (a directory, its ``latest`` link, one segment or a segment's file) at ``path``."""
    path = Path(path)
    if not path.exists() and not any(tf.file_of(path, s).exists() for s in tf.SUFFIXES):
        raise ExportError(f"{path}: no such run (expected a run directory or a segment)")
    stems = tf.segment_stems(path)
    if not stems:
        raise ExportError(f"{path}: no telemetry in it (no telemetry.f64, .npz or telemetry-NNNNNN segments)")
    whole = path.is_dir()
    run_dir = path.resolve() if whole else stems[0].parent.resolve()
    sources = [_open_source(stem) for stem in stems]
    columns = list(sources[0].columns)
    for stem, src in zip(stems, sources):
        if list(src.columns) != columns:
            raise ExportError(f"{stem}: segment unreadable: its columns differ from {stems[0].name}'s")
    metas = [_read_json(tf.file_of(stems[0], ".json")) if tf.file_of(stems[0], ".json").is_file() else {}]
    if len(stems) > 1 and tf.file_of(stems[-1], ".json").is_file():
        metas.append(_read_json(tf.file_of(stems[-1], ".json")))
    meta = metas[-1]
    units = meta.get("units") if isinstance(meta.get("units"), dict) else {}
    events_path = run_dir / EVENTS_FILE
    if events_path.is_file():
        events, source = read_events_jsonl(events_path), EVENTS_FILE
    else:
        events = [_checked_event(e, f"{tf.file_of(stems[-1], '.json')}: events[{i}]")
                  for i, e in enumerate(meta.get("events") or [])]
        source = "sidecar" if events else "none"
    if not whole:  # one segment: the events of its cycles
        first, after = _cycle_window(stems[0])
        events = [e for e in events if (first is None or e["cycle"] >= first) and (after is None or e["cycle"] < after)]
    provenance_path = run_dir / PROVENANCE_FILE
    provenance = _read_json(provenance_path) if provenance_path.is_file() else None
    start = metas[0].get("start_unix_ns", meta.get("start_unix_ns"))
    rate = meta.get("rate_hz")
    clock_starts = {int(e["cycle"]): int(e["start_unix_ns"]) for e in events
                    if e["kind"] == "clock" and _is_number(e.get("start_unix_ns"))}
    for m in metas:
        for entry in m.get("clock_starts") or []:
            if isinstance(entry, dict) and _is_number(entry.get("cycle")) and _is_number(entry.get("start_unix_ns")):
                clock_starts[int(entry["cycle"])] = int(entry["start_unix_ns"])
    return Run(path=run_dir if whole else stems[0], name=run_dir.name if whole else stems[0].name, stems=stems,
               columns=columns, units={c: str(units.get(c, "")) for c in columns}, meta=meta,
               rows=sum(src.rows for src in sources), events=events, events_source=source, provenance=provenance,
               start_ns=int(start) if _is_number(start) else None, clock_starts=sorted(clock_starts.items()),
               rate_hz=float(rate) if isinstance(rate, (int, float)) and rate > 0 else 1000.0, sources=sources)


def chunks(run: Run) -> Iterator[np.ndarray]:
    """Every row of the run in order, as (rows x columns) float64 blocks of at most
    CHUNK_ROWS: one buffer, reused (a block is valid until the next one)."""
    buffer = np.empty((len(run.columns), CHUNK_ROWS), dtype="<f8")  # a contiguous row per column
    for stem, src in zip(run.stems, run.sources):
        yield from segment_blocks(stem, src, run.columns, buffer)


def segment_blocks(stem: Path, src: Any, columns: list[str], buffer: np.ndarray) -> Iterator[np.ndarray]:
    """One segment's rows through ``buffer`` (columns x CHUNK_ROWS)."""
    into = {name: buffer[i] for i, name in enumerate(columns)}
    for start in range(0, src.rows, buffer.shape[1]):
        stop = min(start + buffer.shape[1], src.rows)
        try:
            src.read(columns, start, stop, into, 0)
        except (OSError, ValueError) as exc:
            raise ExportError(f"{stem}: segment unreadable at row {start}: {exc}") from None
        yield buffer[:, :stop - start].T


def _run_dir_time_ns(name: str) -> int | None:
    """The local time in a run directory's name (``YYYYmmdd-HHMMSS-n``), the daemon's start."""
    try:
        return int(time.mktime(time.strptime(name[:15], "%Y%m%d-%H%M%S")) * 1e9)
    except ValueError:
        return None


class Clock:
    """Each row's wall time in ns since the epoch: ``base + deadline_ns``, one base per
    arming (each arming restarts the deadline clock; a new one begins where deadline_ns
    does not grow). An arming's base, the first found of: its clock start (the sidecar's
    ``clock_starts`` or a ``clock`` event: wall-clock ns of its first deadline); for the
    first arming the sidecar's ``start_unix_ns``; the time of the last event at or before
    its first cycle (the arm); for the first arming the run directory's name (to the
    second), else 0 (ns since the loop's start); for a later one a period after the last
    row (the idle gap unknown). Times never go backwards."""

    def __init__(self, run: Run) -> None:
        self.run = run
        self.period_ns = int(round(1e9 / run.rate_hz))
        self.starts = dict(run.clock_starts)
        timed = sorted((e["cycle"], int(e["t_unix"] * 1e9)) for e in run.events if e["t_unix"] is not None)
        self.anchor_cycles = np.array([c for c, _ in timed], dtype=np.int64)
        self.anchor_ns = [t for _, t in timed]
        self.fallback_ns = _run_dir_time_ns(run.path.name if run.path.is_dir() else run.path.parent.name)
        self.bases: set[str] = set()
        self.prev_deadline: float | None = None
        self.prev_ns: int | None = None
        self.base = 0

    def _base_for(self, cycle: int, deadline: float) -> int:
        i = int(np.searchsorted(self.anchor_cycles, cycle, side="right")) - 1
        if cycle in self.starts:
            at, how = self.starts[cycle], "each arming's clock start + deadline_ns"
        elif self.prev_ns is None and self.run.start_ns is not None:
            at, how = self.run.start_ns, "start_unix_ns + deadline_ns"
        elif i >= 0:
            at, how = self.anchor_ns[i], "the arming's event t_unix + deadline_ns"
        elif self.prev_ns is None and self.fallback_ns is not None:
            at, how = self.fallback_ns, "the run directory's name (to the second) + deadline_ns"
        elif self.prev_ns is None:
            at, how = 0, "deadline_ns alone (ns since the loop's start: no wall clock recorded)"
        else:
            at, how = self.prev_ns + self.period_ns, "a period after the previous arming's last row"
        self.bases.add(how)
        self.run.time_base = "; ".join(sorted(self.bases))
        if self.prev_ns is not None:
            at = max(at, self.prev_ns + self.period_ns)
        return at - int(deadline)

    def times(self, cycle: np.ndarray, deadline: np.ndarray) -> np.ndarray:
        """The wall times (int64 ns) of a block of rows, given their cycle and deadline_ns."""
        out = np.empty(len(deadline), dtype=np.int64)
        previous = np.concatenate(([np.inf if self.prev_deadline is None else self.prev_deadline], deadline[:-1]))
        starts = set(np.flatnonzero(deadline <= previous).tolist())  # the first row, and every re-arming
        bounds = sorted({0, len(deadline), *starts})
        for lo, hi in zip(bounds[:-1], bounds[1:]):
            if lo in starts:
                self.base = self._base_for(int(cycle[lo]), float(deadline[lo]))
            out[lo:hi] = self.base + deadline[lo:hi].astype(np.int64)
            self.prev_ns = int(out[hi - 1])
        if len(deadline):
            self.prev_deadline = float(deadline[-1])
        return out


class EventTimes:
    """Each event's time in ns: its t_unix, else (older runs: the sidecar's events) the
    time of the first row at or after its cycle, resolved as the rows stream past."""

    def __init__(self, events: list[dict[str, Any]], period_ns: int) -> None:
        self.events = events
        self.ns: list[int | None] = [None if e["t_unix"] is None else int(e["t_unix"] * 1e9) for e in events]
        self.waiting = sorted((e["cycle"], i) for i, e in enumerate(events) if e["t_unix"] is None)
        self.period_ns = period_ns
        self.last: tuple[int, int] | None = None  # (cycle, ns) of the newest row

    def rows(self, cycle: np.ndarray, times: np.ndarray) -> list[int]:
        """Resolve the waiting events whose cycle a block of rows reaches; their indices."""
        done: list[int] = []
        if not len(cycle):
            return done
        while self.waiting and self.waiting[0][0] <= cycle[-1]:
            c, i = self.waiting.pop(0)
            self.ns[i] = int(times[min(int(np.searchsorted(cycle, c)), len(cycle) - 1)])
            done.append(i)
        self.last = int(cycle[-1]), int(times[-1])
        return done

    def finish(self) -> list[int]:
        """Resolve the events after the last row (a period per cycle after it); their indices."""
        last_cycle, last_ns = self.last or (0, 0)
        for c, i in self.waiting:
            self.ns[i] = last_ns + max(c - last_cycle, 0) * self.period_ns
        done, self.waiting = [i for _, i in self.waiting], []
        return done


class Timeline:
    """The run's rows with their wall times, and its events' times as they resolve: what
    the format writers (:mod:`rtctl.export_mcap`, :mod:`rtctl.export_csv`) are handed."""

    def __init__(self, run: Run) -> None:
        for needed in ("cycle", "deadline_ns"):
            if needed not in run.columns:
                raise ExportError(f"{run.path}: no {needed} column: not a telemetry run of the daemon")
        self.run = run
        self.clock = Clock(run)
        self._events = EventTimes(run.events, self.clock.period_ns)
        self.event_ns = self._events.ns  # each event's time in ns (None until known)
        self.late: list[int] = []  # events after the last row, timed at the end

    def blocks(self) -> Iterator[tuple[np.ndarray, np.ndarray, list[int]]]:
        """(rows, their wall times in ns, the events whose time became known) a block at a
        time; when done, :attr:`late` lists the events timed after the last row."""
        i_cycle, i_deadline = self.run.columns.index("cycle"), self.run.columns.index("deadline_ns")
        for block in chunks(self.run):
            times = self.clock.times(block[:, i_cycle], block[:, i_deadline])
            yield block, times, self._events.rows(block[:, i_cycle], times)
        self.late = self._events.finish()


def attachments(run: Run) -> list[tuple[str, bytes, int]]:
    """(name, bytes, mtime ns) of the files provenance.json lists that are in the run directory."""
    base = run.path if run.path.is_dir() else run.path.parent
    out = []
    for entry in (run.provenance or {}).get("files") or []:
        copy = entry.get("copy") if isinstance(entry, dict) else None
        path = base / str(copy) if copy else None
        if path is None or not path.is_file():
            continue
        try:
            out.append((path.name, path.read_bytes(), int(path.stat().st_mtime * 1e9)))
        except OSError as exc:
            raise ExportError(f"{path}: cannot read it: {exc.strerror or exc}") from None
    return out


def progress(run: Run, what: str):
    """A progress bar on stderr (rows) for a long export; silent for a short one."""
    from tqdm import tqdm

    return tqdm(total=run.rows, unit="rows", unit_scale=True, desc=f"{what} {run.name}", file=sys.stderr,
                disable=run.rows < PROGRESS_MIN_ROWS, mininterval=1.0)


def check_output(path: Path) -> Path:
    """``path`` as a file an export may write; ExportError naming it otherwise."""
    if path.is_dir():
        raise ExportError(f"{path}: is a directory; give a file name in it")
    parent = path.parent if str(path.parent) else Path(".")
    if not parent.is_dir():
        raise ExportError(f"{path}: cannot write it: directory {parent} does not exist")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise ExportError(f"{path}: cannot write it: {parent} is not writable")
    return path


@contextlib.contextmanager
def atomic_output(path: Path, mode: str = "wb", **kwargs: Any):
    """An open file that becomes ``path`` only when the block completes; on any failure
    the temporary file is removed and nothing is left under ``path``."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}.part")
    try:
        f = open(tmp, mode, **kwargs)
    except OSError as exc:
        raise ExportError(f"{path}: cannot write it: {exc.strerror or exc}") from None
    try:
        with f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException as exc:
        with contextlib.suppress(OSError):
            tmp.unlink()
        if isinstance(exc, OSError):
            raise ExportError(f"{path}: cannot write it: {exc.strerror or exc}") from None
        raise


def export_mat(run: Run, out: Path | None) -> list[Path]:
    """Each segment's ``<stem>.mat`` (MAT-file level 5, one 1 x N double per column: what
    the daemon writes with ``telemetry.mat = true``), beside the segment or in the
    directory ``out``. A segment that has its .mat keeps it (it is listed, not rewritten);
    one whose .f64 was deleted is read from its .npz through a temporary raw file."""
    if out is not None and not out.is_dir():
        raise ExportError(f"{out}: --out for --mat is a directory to write the segments' .mat files in; "
                          f"it does not exist")
    written = []
    for stem in run.stems:
        target = (out / stem.name if out is not None else stem).with_name(f"{stem.name}.mat")
        if out is None and target.is_file():
            written.append(target)
            continue
        check_output(target)
        raw = tf.file_of(stem, ".f64")
        try:
            if raw.is_file():
                export_columns(raw, run.columns, {target: "mat"})
            else:
                _mat_from_rows(stem, run.sources[run.stems.index(stem)], run.columns, target)
        except OSError as exc:
            raise ExportError(f"{target}: cannot write it: {exc.strerror or exc}") from None
        except ValueError as exc:
            raise ExportError(f"{stem}: segment unreadable: {exc}") from None
        written.append(target)
    return written


def _mat_from_rows(stem: Path, src: Any, columns: list[str], target: Path) -> None:
    """A segment without its raw rows (deleted once its .npz was there): its rows to a
    temporary raw file, then exported as the daemon does, in bounded memory."""
    tmp = target.with_name(f".{target.name}.{os.getpid()}.f64")
    buffer = np.empty((len(columns), CHUNK_ROWS), dtype="<f8")
    try:
        with open(tmp, "wb") as f:
            for block in segment_blocks(stem, src, columns, buffer):
                f.write(np.ascontiguousarray(block).tobytes())
        export_columns(tmp, columns, {target: "mat"})
    finally:
        tmp.unlink(missing_ok=True)


def export_run(run: Path, fmt: str, out: Path | None) -> list[Path]:
    """Export the run at ``run`` as ``fmt`` (mcap, csv or mat) to ``out`` (default: beside
    the run, named after it); the files written. ExportError for any problem, named."""
    if fmt not in FORMATS:
        raise ExportError(f"unknown export format {fmt!r}: choose one of {', '.join(FORMATS)}")
    source = open_run(Path(run))
    beside = source.path.parent / source.name
    if fmt == "mcap":
        return [_export_mcap(source, check_output(Path(out) if out is not None else
                                                  beside.with_name(f"{source.name}.mcap")))]
    if fmt == "csv":
        stem = Path(out) if out is not None else beside
        return _export_csv(source, stem.with_suffix("") if stem.suffix == ".csv" else stem)
    return export_mat(source, Path(out) if out is not None else None)


def _export_mcap(run: Run, out: Path) -> Path:
    from .export_mcap import write_mcap

    timeline, files = Timeline(run), attachments(run)
    with atomic_output(out) as f, progress(run, "mcap") as bar:
        write_mcap(f, run, timeline, files, bar.update)
    return out


def _export_csv(run: Run, stem: Path) -> list[Path]:
    from .export_csv import write_events, write_telemetry

    telemetry = check_output(stem.with_name(f"{stem.name}-telemetry.csv"))
    events = check_output(stem.with_name(f"{stem.name}-events.csv"))
    timeline = Timeline(run)
    with atomic_output(telemetry, "w", newline="", encoding="utf-8") as f, progress(run, "csv") as bar:
        write_telemetry(f, run.columns, run.units, timeline.blocks(), bar.update)
    with atomic_output(events, "w", newline="", encoding="utf-8") as f:
        write_events(f, run.events, timeline.event_ns)
    return [telemetry, events]
