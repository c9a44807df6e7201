"""Lossless per-cycle telemetry: a preallocated ring the loop writes into, a writer
thread that streams it to disk in segments, and their exports.

The loop writes one float64 row per cycle into the ring (no allocation: the row is a
view into a preallocated array). A writer thread appends finished rows to the open
segment's ``.f64`` (raw little-endian float64, the columns, their units and the run's
meta in its ``.json`` sidecar) every ``flush_s`` and fsyncs, so a SIGKILL loses at most
that much. A segment closes when it holds ``rotate_bytes`` of rows or is ``rotate_s``
old; then its ``.npz`` (numpy / pandas: ``pandas.DataFrame(dict(np.load(f)))``) and, if
asked, ``.mat`` (MATLAB) are written from its rows, a chunk at a time between the ring's
drains (:mod:`.column_export`): the writer's memory is the ring and one fixed buffer,
whatever the run's length. A run that never rotates keeps ``telemetry.*``; the first
rotation renames it ``telemetry-000000.*`` and the next segments follow
(:mod:`.telemetry_files` names and reads them; docs/telemetry.md).

Every run gets a directory of its own (:func:`new_run_dir`: ``<root>/<date>-<time>-<n>``,
and ``<root>/latest`` pointing at the newest), so a restart never overwrites a run.

Nothing is dropped or hidden: if the writer falls a full ring behind, the loop is
told (``overflowed``); if a write, a rotation or an export fails (disk full, I/O error,
the directory removed) the writer stops, keeps the error in :attr:`TelemetryWriter.error`
and calls ``on_error``, and the supervisor stops the rig with that reason.
"""

from __future__ import annotations

import errno
import json
import os
import sys
import threading
import time
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from ..jsonout import strict_dumps
from .column_export import ExportBuffer, export_columns
from .telemetry_files import STEM, file_of, load, load_meta, read_raw, segment_stem, segment_stems

__all__ = ["STEM", "TIMING_COLUMNS", "TelemetryRing", "TelemetryWriter", "columns_for", "export", "load",
           "load_meta", "new_run_dir", "read_raw", "segment_stems", "units_for"]

_LITTLE = sys.byteorder == "little"


def columns_for(state_names: tuple[str, ...], n2: int) -> tuple[str, ...]:
    """The telemetry columns, in order."""
    return (
        "cycle", "deadline_ns", "wake_ns", "lateness_us", "sensor_latency_us", "sync_to_command_us", "cycle_us",
        "cart_counts", "pend_counts", "driver_time_us",
        *(f"est_{n}" for n in state_names), *(f"diff_{n}" for n in state_names),
        *(f"z1_{i}" for i in range(n2)), *(f"z2_{i}" for i in range(n2)), *(f"chi_{i}" for i in range(n2)),
        *(f"u_{i}" for i in range(n2)),
        "force_raw", "force_cmd", "ref", "mode", "kernel_status", "sensor_ok", "sensor_age", "sensors_late",
        "sensors_stale", "malformed_frames", "overrun", "skipped",
    )


# Columns that depend on wall-clock time: the measurements, and the running count of bad
# frames (which cycle reads a corrupted frame depends on how the bytes fell into reads).
# Everything else is a function of the SENSORs and the commands: what a lockstep bench
# reproduces bit for bit.
TIMING_COLUMNS = frozenset({"deadline_ns", "wake_ns", "lateness_us", "sensor_latency_us", "sync_to_command_us",
                            "cycle_us", "overrun", "skipped", "malformed_frames"})


# Units of the columns that do not depend on the plant; est_/diff_ take the plant's state
# units, ref the actuated coordinate's, force_* its input's, the law's z1/z2/chi/u the
# actuated coordinate's unit times s^0, s^-1, s^1, s^-2 (chi' = z1, u = q2'').
FIXED_UNITS = {
    "cycle": "cycle", "deadline_ns": "ns since the loop's start", "wake_ns": "ns since the loop's start",
    "lateness_us": "us", "sensor_latency_us": "us", "sync_to_command_us": "us", "cycle_us": "us",
    "cart_counts": "counts", "pend_counts": "counts", "driver_time_us": "us (the driver's clock)",
    "mode": "rtctl.runtime.modes.Mode", "kernel_status": "code", "sensor_ok": "0/1", "sensor_age": "cycles",
    "sensors_late": "SENSORs", "sensors_stale": "SENSORs", "malformed_frames": "frames (running count)",
    "overrun": "0/1", "skipped": "deadlines",
}


def units_for(columns: Sequence[str], plant: str | None) -> dict[str, str]:
    """Each column's unit ('' where unknown: another plant's columns, or no plant named)."""
    units = {c: FIXED_UNITS.get(c, "") for c in columns}
    try:
        import plants

        model = plants.get(str(plant))
    except (KeyError, ValueError, ImportError):
        return units
    state = dict(model.state_units)
    q2 = state.get(model.actuated[0], "")
    law = {"z1": q2, "z2": f"{q2}/s", "chi": f"{q2} s", "u": f"{q2}/s^2"}
    force = (getattr(model, "input_units", None) or ("",))[0]
    for c in columns:
        kind, _, name = c.partition("_")
        if kind in ("est", "diff") and name in state:
            units[c] = state[name]
        elif kind in law and name.isdigit():
            units[c] = law[kind]
        elif c in ("force_raw", "force_cmd"):
            units[c] = force
        elif c == "ref":
            units[c] = q2
    return units


class TelemetryRing:
    """Preallocated rows; ``row()`` hands the loop the next one to fill."""

    def __init__(self, columns: tuple[str, ...], rows: int) -> None:
        self.columns = columns
        self.index = {c: i for i, c in enumerate(columns)}
        self.data = np.zeros((rows, len(columns)), dtype=np.float64)
        self.rows = rows
        self.head = 0          # rows written by the loop (monotonic)
        self.tail = 0          # rows persisted by the writer (monotonic)

    @property
    def overflowed(self) -> bool:
        return self.head - self.tail >= self.rows

    def row(self) -> np.ndarray:
        """The next row (a view); call :meth:`commit` when it is filled."""
        return self.data[self.head % self.rows]

    def commit(self) -> None:
        self.head += 1


def new_run_dir(root: str | Path) -> Path:
    """A fresh directory for one run under ``root``: ``<YYYYmmdd-HHMMSS>-<n>`` (n counts
    the runs in ``root``), and ``root/latest`` pointed at it. Never reuses a directory."""
    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    number = 1 + sum(1 for p in root.iterdir() if p.is_dir() and not p.is_symlink())
    stamp = time.strftime("%Y%m%d-%H%M%S")
    while True:
        run = root / f"{stamp}-{number}"
        try:
            run.mkdir()
            break
        except FileExistsError:
            number += 1
    latest = root / "latest"
    tmp = root / f".latest-{os.getpid()}"
    tmp.unlink(missing_ok=True)
    tmp.symlink_to(run.name)
    os.replace(tmp, latest)  # atomic: a reader sees the old run or the new one
    return run


class _Failure(Exception):
    """A telemetry failure, worded: what could not be done, to which file, and why."""


def _why(exc: OSError) -> str:
    where = f"{exc.filename}: " if getattr(exc, "filename", None) else ""
    return f"{where}{exc.strerror or exc}"


class TelemetryWriter(threading.Thread):
    """Streams a ring to segments of ``<stem>.f64``; ``stop()`` drains it and exports the last.

    ``rotate_bytes`` (0 = never) and ``rotate_s`` (0 = never; measured on ``clock``) close
    the open segment and start the next; a closed segment's exports are written in the
    writer thread between drains. A failure never kills the thread silently: the error is
    kept in :attr:`error`, ``on_error(text)`` is called (the daemon makes it a trip), and
    the thread stops. Memory: the ring (the loop's) and one export buffer
    (:attr:`buffer_bytes`), for a run of any length."""

    def __init__(self, ring: TelemetryRing, stem: str | Path, *, flush_s: float = 0.05, mat: bool = False,
                 meta: dict | None = None, on_error: Callable[[str], None] | None = None,
                 on_start: Callable[[], None] | None = None, rotate_bytes: int = 0, rotate_s: float = 0.0,
                 clock: Callable[[], float] = time.monotonic) -> None:
        super().__init__(name="rtctl-telemetry", daemon=True)
        row_bytes = 8 * len(ring.columns)
        if rotate_bytes < 0 or 0 < rotate_bytes < row_bytes:
            raise ValueError(f"rotate_bytes must be 0 (never) or at least one row ({row_bytes} bytes), "
                             f"got {rotate_bytes}")
        if rotate_s < 0:
            raise ValueError(f"rotate_s must be 0 (never) or positive, got {rotate_s}")
        self.ring = ring
        self.stem = Path(stem)
        self.stem.parent.mkdir(parents=True, exist_ok=True)
        self.flush_s = flush_s
        self.mat = mat
        meta = dict(meta or {})
        self.meta = {"columns": list(ring.columns), "units": units_for(ring.columns, meta.get("plant")), **meta}
        self.rotate_rows = rotate_bytes // row_bytes
        self.rotate_s = rotate_s
        self.error: str | None = None
        self.on_error = on_error
        self.on_start = on_start
        self._clock = clock
        self._stop_event = threading.Event()
        self._extra: dict[str, Any] = {}
        self._finished = False
        self._buffer = ExportBuffer(len(ring.columns))  # allocated now, not at the first rotation
        self._cycle = ring.index.get("cycle")
        self._next_flush = 0.0
        # the open segment
        self._index = 0
        self._rotated = False
        self._exported = 0  # segments before this one have their exports
        self._first_row = 0
        self._rows = 0
        self._first_cycle: int | None = None
        self._last_cycle: int | None = None
        self._opened_at = clock()
        self._raw: Any = open(file_of(self.stem, ".f64"), "wb")
        self._write_sidecar(self._index, closed=False)

    @property
    def buffer_bytes(self) -> int:
        """The writer's own buffer: what it holds besides the ring, however long the run."""
        return self._buffer.nbytes

    @property
    def segments(self) -> int:
        """Segments so far, the open one included."""
        return self._index + 1

    def _segment(self, index: int) -> Path:
        return segment_stem(self.stem, index) if self._rotated else self.stem

    def _write_sidecar(self, index: int, *, closed: bool) -> None:
        """The segment's sidecar, replaced whole (a reader never sees half of one)."""
        meta = {**self.meta, "segment": index, "first_row": self._first_row, "rows": self._rows if closed else None,
                "first_cycle": self._first_cycle, "last_cycle": self._last_cycle if closed else None,
                "closed": closed}
        path = file_of(self._segment(index), ".json")
        tmp = file_of(self._segment(index), ".json.tmp")
        try:
            tmp.write_text(strict_dumps(meta, indent=1, default=str))
            os.replace(tmp, path)
        except OSError:
            try:
                tmp.unlink(missing_ok=True)
            except OSError:
                pass  # the directory may be gone
            raise

    def _drain(self) -> None:
        """Every finished row to the open segment, fsynced; rotations where they fall."""
        try:
            self._drain_rows()
        except OSError as exc:
            raise _Failure(f"cannot write {file_of(self._segment(self._index), '.f64')}: "
                           f"{exc.strerror or exc}") from None

    def _drain_rows(self) -> None:
        ring = self.ring
        head = ring.head  # read once: the loop may advance it meanwhile
        while ring.tail < head:
            start = ring.tail % ring.rows
            count = min(head - ring.tail, ring.rows - start)
            if self.rotate_rows:
                count = min(count, self.rotate_rows - self._rows)
            block = ring.data[start:start + count]
            self._raw.write(memoryview(block if _LITTLE else block.astype("<f8")).cast("B"))
            if self._cycle is not None:  # a count, stored as the float64 of the row
                if self._rows == 0:
                    self._first_cycle = int(block[0, self._cycle])
                self._last_cycle = int(block[-1, self._cycle])
            self._rows += count
            ring.tail += count
            if self.rotate_rows and self._rows >= self.rotate_rows:
                self._rotate()
        self._raw.flush()
        os.fsync(self._raw.fileno())
        self._check_file()
        if self.rotate_s and self._rows and self._clock() - self._opened_at >= self.rotate_s:
            self._rotate()
        self._next_flush = time.monotonic() + self.flush_s

    def _drain_if_due(self) -> None:
        if time.monotonic() >= self._next_flush:
            self._drain()

    def _check_file(self) -> None:
        """The stream is still on disk under its name: a removed run directory (or file) would
        take every row written since with it, unseen until the stop's export fails."""
        st = os.fstat(self._raw.fileno())
        try:
            same = st.st_nlink > 0 and os.stat(file_of(self._segment(self._index), ".f64")).st_ino == st.st_ino
        except FileNotFoundError:
            same = False
        if not same:
            raise OSError(errno.ENOENT, "it was removed while being written (the rows since would be lost)")

    def _close_raw(self) -> None:
        raw, self._raw = self._raw, None
        if raw is None:
            return
        try:
            raw.flush()
            os.fsync(raw.fileno())
        finally:
            raw.close()

    def _rotate(self) -> None:
        """Close the open segment (its rows fsynced, its sidecar final) and open the next;
        the closed one's exports follow in :meth:`_export_pending`. Until the next file is
        open the closed segment stays the current one, so a failure leaves nobody's file
        removed and the closed segment still exported at the stop."""
        after = self._index + 1
        try:
            self._close_raw()
            if not self._rotated:  # the run's first rotation: telemetry.* becomes segment 0
                target = file_of(segment_stem(self.stem, 0), ".f64")
                if target.exists():
                    raise FileExistsError(errno.EEXIST, os.strerror(errno.EEXIST), str(target))
                os.rename(file_of(self.stem, ".f64"), target)
                self._rotated = True
                self._write_sidecar(0, closed=True)
                file_of(self.stem, ".json").unlink(missing_ok=True)
            else:
                self._write_sidecar(self._index, closed=True)
            raw = open(file_of(segment_stem(self.stem, after), ".f64"), "xb")  # never over another file
        except OSError as exc:
            raise _Failure(f"cannot rotate to segment {after}: {_why(exc)}") from None
        self._raw, self._index = raw, after
        self._first_row += self._rows
        self._rows, self._first_cycle, self._last_cycle = 0, None, None
        self._opened_at = self._clock()
        try:
            self._write_sidecar(self._index, closed=False)
        except OSError as exc:
            raise _Failure(f"cannot rotate to segment {after}: {_why(exc)}") from None

    def _export(self, index: int, between: Callable[[], None] | None) -> None:
        stem = self._segment(index)
        targets = {file_of(stem, ".npz"): "npz"}
        if self.mat:
            targets[file_of(stem, ".mat")] = "mat"
        try:
            export_columns(file_of(stem, ".f64"), self.ring.columns, targets, buffer=self._buffer, between=between)
        except OSError as exc:
            raise _Failure(f"cannot export {stem.name}: {_why(exc)}") from None
        self._exported = index + 1

    def _export_pending(self) -> None:
        while self._exported < self._index:  # a drain between chunks may close another segment
            self._export(self._exported, between=self._drain_if_due)

    def _failed(self, exc: _Failure | OSError) -> None:
        if isinstance(exc, OSError):  # from a drain: the open segment's rows could not be written
            exc = _Failure(f"cannot write {file_of(self._segment(self._index), '.f64')}: {exc.strerror or exc}")
        self.error = str(exc)
        if self.on_error is not None:
            self.on_error(self.error)

    def run(self) -> None:
        if self.on_start is not None:
            self.on_start()
        try:
            while not self._stop_event.wait(self.flush_s):
                self._drain()
                self._export_pending()
        except (_Failure, OSError) as exc:
            self._failed(exc)
            return  # stop() finishes what it can
        self._finish()

    def _finish(self) -> None:
        """The stop: the last rows, the last segment's sidecar (with the stop's meta) and
        every export still owed. Each step runs whatever the others did; the first
        failure is the one kept."""
        self._finished = True
        if self.error is None:
            try:
                self._drain()
            except (_Failure, OSError) as exc:
                self._failed(exc)
        try:
            self._close_raw()
        except OSError as exc:
            if self.error is None:
                self._failed(exc)
        if self._index > 0 and self._rows == 0:  # rotated just before the stop: no empty segment
            for suffix in (".f64", ".json"):
                try:
                    file_of(self._segment(self._index), suffix).unlink(missing_ok=True)
                except OSError:
                    pass
            self._index -= 1
            self._first_row -= self._segment_rows(self._index)
            self._rows = self._segment_rows(self._index)
            self._first_cycle, self._last_cycle = self._sidecar_cycles(self._index)
        self.meta.update(self._extra)
        if self.error is not None:
            self.meta["telemetry_error"] = self.error
        try:
            self._write_sidecar(self._index, closed=True)
        except OSError as exc:
            if self.error is None:
                self.error = f"cannot write {self._segment(self._index).name}.json: {_why(exc)}"
        for index in range(self._exported, self._index + 1):
            try:
                self._export(index, between=None)
            except (_Failure, ValueError) as exc:
                if self.error is None:
                    self.error = str(exc)

    def _segment_rows(self, index: int) -> int:
        try:
            return os.path.getsize(file_of(self._segment(index), ".f64")) // (8 * len(self.ring.columns))
        except OSError:
            return 0

    def _sidecar_cycles(self, index: int) -> tuple[int | None, int | None]:
        try:
            meta = json.loads(file_of(self._segment(index), ".json").read_text())
            return meta.get("first_cycle"), meta.get("last_cycle")
        except (OSError, ValueError):
            return None, None

    def stop(self, extra_meta: dict[str, Any] | None = None) -> dict[str, Any]:
        """Drain, close and export (never raises: a failure is in :attr:`error`); the
        files written. ``extra_meta`` goes into the last segment's sidecar (events, the
        fault). A run that never rotated: ``raw``, ``npz`` (``mat``) as ever; a rotated
        run: the same keys for its last segment, ``run`` (the directory) and
        ``segments`` (every segment's stem, oldest first)."""
        self._extra = dict(extra_meta or {})
        self._stop_event.set()
        if self.is_alive():
            self.join()
        if not self._finished:  # never started, or stopped by a failure
            self._finish()
        last = self._segment(self._index)
        files: dict[str, Any] = {"raw": str(file_of(last, ".f64"))}
        if self._exported > self._index:
            files["npz"] = str(file_of(last, ".npz"))
            if self.mat:
                files["mat"] = str(file_of(last, ".mat"))
        if self._rotated:
            files["run"] = str(self.stem.parent)
            files["segments"] = [str(self._segment(i)) for i in range(self._index + 1)]
        return files


def export(stem: str | Path, *, mat: bool = False) -> dict[str, str]:
    """Write ``<stem>.npz`` (and ``.mat``) from ``<stem>.f64`` and its sidecar's columns, in
    bounded memory; the files."""
    stem = Path(stem)
    columns = json.loads(file_of(stem, ".json").read_text())["columns"]
    targets = {file_of(stem, ".npz"): "npz"}
    if mat:
        targets[file_of(stem, ".mat")] = "mat"
    export_columns(file_of(stem, ".f64"), columns, targets)
    return {"raw": str(file_of(stem, ".f64")), **{kind: str(path) for path, kind in targets.items()}}
