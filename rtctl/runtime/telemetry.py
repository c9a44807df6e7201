"""Lossless per-cycle telemetry: a preallocated ring the loop writes into, a writer
thread that streams it to disk, and the export formats.

The loop writes one float64 row per cycle into the ring (no allocation: the
row is a view into a preallocated array). A writer thread appends finished rows
to ``<stem>.f64`` (raw little-endian float64, the column names in
``<stem>.json``) every ``flush_s`` and fsyncs, so a SIGKILL loses at most that
much; on a clean stop (including SIGTERM) it drains everything and writes
``<stem>.npz`` (numpy / pandas: ``pandas.DataFrame(dict(np.load(f)))``) and,
if asked, ``<stem>.mat`` (MATLAB, via scipy.io.savemat).

Every run gets a directory of its own (:func:`new_run_dir`: ``<root>/<date>-<time>-<n>``,
and ``<root>/latest`` pointing at the newest), so a restart never overwrites a run.

Nothing is dropped or hidden: if the writer falls a full ring behind, the loop is
told (``overflowed``); if a write fails (disk full, I/O error) the writer stops,
keeps the error in :attr:`TelemetryWriter.error` and calls ``on_error``, and the
supervisor stops the rig with that reason.
"""

from __future__ import annotations

import errno
import json
import os
import threading
import time
from pathlib import Path
from typing import Any, Callable

import numpy as np

STEM = "telemetry"  # file stem inside a run directory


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


class TelemetryWriter(threading.Thread):
    """Streams a ring to ``<stem>.f64``; ``stop()`` drains it and writes the exports.

    A failed write never kills the thread silently: the error is kept in :attr:`error`,
    ``on_error(text)`` is called (the daemon makes it a trip), and the thread stops."""

    def __init__(self, ring: TelemetryRing, stem: str | Path, *, flush_s: float = 0.05, mat: bool = False,
                 meta: dict | None = None, on_error: Callable[[str], None] | None = None,
                 on_start: Callable[[], None] | None = None) -> None:
        super().__init__(name="rtctl-telemetry", daemon=True)
        self.ring = ring
        self.stem = Path(stem)
        self.stem.parent.mkdir(parents=True, exist_ok=True)
        self.flush_s = flush_s
        self.mat = mat
        self.meta = {"columns": list(ring.columns), **(meta or {})}
        self.error: str | None = None
        self.on_error = on_error
        self.on_start = on_start
        self._stop_event = threading.Event()
        self._raw = open(self.stem.with_suffix(".f64"), "wb")
        self._write_sidecar()

    def _write_sidecar(self) -> None:
        self.stem.with_suffix(".json").write_text(json.dumps(self.meta, indent=1, default=str))

    def _drain(self) -> None:
        ring = self.ring
        head = ring.head  # read once: the loop may advance it meanwhile
        while ring.tail < head:
            start = ring.tail % ring.rows
            count = min(head - ring.tail, ring.rows - start)
            self._raw.write(ring.data[start:start + count].astype("<f8", copy=False).tobytes())
            ring.tail += count
        self._raw.flush()
        os.fsync(self._raw.fileno())
        self._check_file()

    def _check_file(self) -> None:
        """The stream is still on disk under its name: a removed run directory (or file) would
        take every row written since with it, unseen until the stop's export fails."""
        st = os.fstat(self._raw.fileno())
        try:
            same = st.st_nlink > 0 and os.stat(self.stem.with_suffix(".f64")).st_ino == st.st_ino
        except FileNotFoundError:
            same = False
        if not same:
            raise OSError(errno.ENOENT, "it was removed while being written (the rows since would be lost)")

    def _failed(self, exc: OSError) -> None:
        self.error = f"cannot write {self.stem.with_suffix('.f64')}: {exc.strerror or exc}"
        if self.on_error is not None:
            self.on_error(self.error)

    def run(self) -> None:
        if self.on_start is not None:
            self.on_start()
        try:
            while not self._stop_event.wait(self.flush_s):
                self._drain()
            self._drain()
        except OSError as exc:
            self._failed(exc)

    def stop(self, extra_meta: dict[str, Any] | None = None) -> dict[str, str]:
        """Drain, close and export (never raises: a failure is in :attr:`error`); the
        files written. ``extra_meta`` goes into the JSON sidecar (events, the fault)."""
        self._stop_event.set()
        if self.is_alive():
            self.join()
        elif self.error is None:
            try:
                self._drain()
            except OSError as exc:
                self._failed(exc)
        files = {"raw": str(self.stem.with_suffix(".f64"))}
        try:
            self._raw.close()
        except OSError as exc:
            if self.error is None:
                self._failed(exc)
        try:
            self.meta.update(extra_meta or {})
            if self.error is not None:
                self.meta["telemetry_error"] = self.error
            self._write_sidecar()
            files.update(export(self.stem, mat=self.mat))
        except (OSError, ValueError) as exc:
            if self.error is None:
                self.error = f"cannot export {self.stem}: {getattr(exc, 'strerror', None) or exc}"
        return files


def read_raw(stem: str | Path) -> dict[str, np.ndarray]:
    """Columns of a (possibly unfinished) ``<stem>.f64`` by name."""
    stem = Path(stem)
    columns = json.loads(stem.with_suffix(".json").read_text())["columns"]
    raw = np.fromfile(stem.with_suffix(".f64"), dtype="<f8")
    rows = raw.size // len(columns)
    table = raw[: rows * len(columns)].reshape(rows, len(columns))
    return {c: table[:, i] for i, c in enumerate(columns)}


def export(stem: str | Path, *, mat: bool = False) -> dict[str, str]:
    stem = Path(stem)
    data = read_raw(stem)
    written = {"raw": str(stem.with_suffix(".f64"))}
    np.savez(stem.with_suffix(".npz"), **data)
    written["npz"] = str(stem.with_suffix(".npz"))
    if mat:
        import scipy.io

        scipy.io.savemat(stem.with_suffix(".mat"), {k.replace(".", "_"): v for k, v in data.items()})
        written["mat"] = str(stem.with_suffix(".mat"))
    return written


def _stem_of(path: str | Path) -> Path:
    p = Path(path)
    if p.is_dir():  # a run directory (or the `latest` link to one)
        return p / STEM
    return p.with_suffix("") if p.suffix in (".f64", ".json", ".npz", ".mat") else p


def load(path: str | Path) -> dict[str, np.ndarray]:
    """A telemetry log by any of its names: a run directory, its .npz, .f64, .json or stem."""
    p = Path(path)
    if p.suffix == ".npz" and p.is_file():
        with np.load(p) as f:
            return {k: f[k] for k in f.files}
    stem = _stem_of(p)
    if stem.with_suffix(".npz").is_file():
        with np.load(stem.with_suffix(".npz")) as f:
            return {k: f[k] for k in f.files}
    if stem.with_suffix(".f64").exists():
        return read_raw(stem)
    raise FileNotFoundError(f"no telemetry at {str(path)!r} (expected a run directory, a .npz, or a .f64 with its .json)")


def load_meta(path: str | Path) -> dict[str, Any]:
    """The JSON sidecar of a log (columns, plant, rate, events, fault); {} if there is none."""
    sidecar = _stem_of(path).with_suffix(".json")
    try:
        return json.loads(sidecar.read_text())
    except (OSError, ValueError):
        return {}
