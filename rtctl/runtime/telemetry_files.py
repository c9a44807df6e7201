"""A run's telemetry files: their names, and reading them back in bounded memory.

A run that never rotated holds ``telemetry.f64`` (raw rows), ``telemetry.json`` (the
sidecar) and, once it stopped, ``telemetry.npz`` (``.mat``). A rotated run holds segments
``telemetry-000000.*``, ``telemetry-000001.*``, ... each complete on its own, in cycle
order (docs/telemetry.md). A path names a stem (its suffix dropped): a stem with files of
its own is that one segment; a stem whose files were rotated into ``<stem>-NNNNNN`` is the
whole run, as is its directory.

Readers never map a file (the daemon runs under mlockall, where a mapping is locked): an
``.npz`` column is read at its offset into the array returned, raw rows a chunk at a time.
"""

from __future__ import annotations

import json
import re
import struct
import zipfile
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from .column_export import read_exactly

STEM = "telemetry"  # file stem inside a run directory
SUFFIXES = (".f64", ".json", ".npz", ".mat")
ITEM = 8  # bytes of a float64
READ_CHUNK_ROWS = 4096  # raw rows read at a time


def file_of(stem: str | Path, suffix: str) -> Path:
    """``<stem><suffix>`` (not Path.with_suffix: a stem may hold a dot)."""
    stem = Path(stem)
    return stem.with_name(stem.name + suffix)


def segment_stem(base: str | Path, index: int) -> Path:
    """The stem of a rotated run's segment ``index``: ``<base>-000042``."""
    base = Path(base)
    return base.with_name(f"{base.name}-{index:06d}")


def _stem_of(path: str | Path) -> Path:
    p = Path(path)
    if p.is_dir():  # a run directory (or the `latest` link to one)
        return p / STEM
    return p.with_suffix("") if p.suffix in SUFFIXES else p


def _rotated(base: Path) -> list[Path]:
    """The segments ``<base>-NNNNNN`` with rows on disk, by index."""
    pattern = re.compile(re.escape(base.name) + r"-(\d{6,})\.(?:f64|npz)")
    try:
        names = [p.name for p in base.parent.iterdir()]
    except (FileNotFoundError, NotADirectoryError):
        return []
    found = {int(m.group(1)) for m in map(pattern.fullmatch, names) if m}
    return [segment_stem(base, i) for i in sorted(found)]


def _has_rows(stem: Path) -> bool:
    return file_of(stem, ".npz").is_file() or file_of(stem, ".f64").is_file()


def segment_stems(path: str | Path) -> list[Path]:
    """The stems of the segments ``path`` names, oldest first: one for a segment or a run
    that never rotated, every segment for a rotated run; [] where there is no telemetry."""
    stem = _stem_of(path)
    if _has_rows(stem):
        return [stem]
    return _rotated(stem)


def load_meta(path: str | Path) -> dict[str, Any]:
    """The sidecar (columns, units, plant, rate, first and last cycle; at the stop the
    events and the fault) of a segment, or of a run's newest segment; {} if there is none."""
    stems = segment_stems(path) or [_stem_of(path)]
    try:
        return json.loads(file_of(stems[-1], ".json").read_text())
    except (OSError, ValueError):
        return {}


class _Raw:
    """A segment's raw rows (``<stem>.f64``, the column names in ``<stem>.json``); only whole
    rows count (the writer may be half-way through one)."""

    def __init__(self, stem: Path) -> None:
        self.path = file_of(stem, ".f64")
        self.columns = list(json.loads(file_of(stem, ".json").read_text())["columns"])
        self.rows = self.path.stat().st_size // (ITEM * len(self.columns))

    def dtype(self, name: str) -> np.dtype:
        return np.dtype("<f8")

    def read(self, names: Sequence[str], start: int, stop: int, out: dict[str, np.ndarray], at: int) -> None:
        index = [self.columns.index(n) for n in names]
        chunk = np.empty((min(READ_CHUNK_ROWS, max(stop - start, 0)), len(self.columns)), dtype="<f8")
        with open(self.path, "rb") as f:
            f.seek(start * ITEM * len(self.columns))
            row = start
            while row < stop:
                n = min(len(chunk), stop - row)
                view = memoryview(chunk[:n]).cast("B")
                while view.nbytes:
                    got = f.readinto(view)
                    if not got:
                        raise ValueError(f"{self.path} shrank while being read")
                    view = view[got:]
                for name, i in zip(names, index):
                    out[name][at + row - start:at + row - start + n] = chunk[:n, i]
                row += n


def _npy_header(f) -> tuple[tuple[int, ...], np.dtype] | None:
    """The shape and dtype of the .npy array starting at ``f``'s position (left after its
    header); None for a header version this reader leaves to np.load."""
    read = {(1, 0): np.lib.format.read_array_header_1_0,
            (2, 0): np.lib.format.read_array_header_2_0}.get(np.lib.format.read_magic(f))
    if read is None:
        return None
    shape, _, dtype = read(f)
    return shape, dtype


class _Npz:
    """An ``.npz``'s 1-D members, each read at its offset in the file (a stored member: what
    np.savez and the writer's export write); any other member through np.load."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.members: dict[str, tuple[int | None, int, np.dtype]] = {}  # name -> (data offset, length, dtype)
        with open(path, "rb") as f, zipfile.ZipFile(f) as zf:
            for info in zf.infolist():
                if not info.filename.endswith(".npy"):
                    continue
                name = info.filename[:-4]
                if info.compress_type == zipfile.ZIP_STORED:
                    f.seek(info.header_offset + 26)
                    name_len, extra_len = struct.unpack("<HH", f.read(4))
                    f.seek(info.header_offset + 30 + name_len + extra_len)
                    header = _npy_header(f)
                    if header is not None and len(header[0]) == 1 and not header[1].hasobject:
                        self.members[name] = (f.tell(), header[0][0], header[1])
                        continue
                with zf.open(info) as member:
                    header = _npy_header(member)
                shape = (1,) if header is None or not header[0] else header[0]
                self.members[name] = (None, shape[0], np.dtype("O") if header is None else header[1])
        self.columns = list(self.members)
        lengths = {length for _, length, _ in self.members.values()}
        if len(lengths) > 1:
            raise ValueError(f"{path}: its arrays differ in length ({sorted(lengths)}): not a telemetry segment")
        self.rows = lengths.pop() if lengths else 0

    def dtype(self, name: str) -> np.dtype:
        return self.members[name][2]

    def read(self, names: Sequence[str], start: int, stop: int, out: dict[str, np.ndarray], at: int) -> None:
        with open(self.path, "rb") as f:
            for name in names:
                offset, _, dtype = self.members[name]
                target = out[name][at:at + stop - start]
                if offset is None:
                    with np.load(self.path, allow_pickle=False) as npz:
                        target[...] = npz[name][start:stop]
                    continue
                f.seek(offset + start * dtype.itemsize)
                read_exactly(f, target, f"{self.path}: {name} is shorter than its header says")


def _source(stem: Path) -> _Raw | _Npz:
    npz = file_of(stem, ".npz")
    return _Npz(npz) if npz.is_file() else _Raw(stem)


def load(path: str | Path, *, last_rows: int | None = None,
         columns: Sequence[str] | None = None) -> dict[str, np.ndarray]:
    """A telemetry log's columns by name: a run directory (every segment, in cycle order),
    one segment, or any of their files (.npz, .f64, .json) or stems.

    ``last_rows``: only the newest N rows (the memory is N rows, whatever the run's
    length); ``columns``: only those columns. A segment's ``.npz`` is read where it exists,
    else its raw rows (the open segment of a running writer)."""
    if last_rows is not None and (isinstance(last_rows, bool) or not isinstance(last_rows, int) or last_rows < 0):
        raise ValueError(f"last_rows must be a whole number of rows >= 0, got {last_rows!r}")
    stems = segment_stems(path)
    if not stems:
        raise FileNotFoundError(f"no telemetry at {str(path)!r} (expected a run directory, a .npz, "
                                f"or a .f64 with its .json)")
    if len(stems) == 1 and last_rows is None and columns is None and file_of(stems[0], ".npz").is_file():
        with np.load(file_of(stems[0], ".npz")) as f:  # one whole .npz: every member as numpy gives it
            return {k: f[k] for k in f.files}
    # the newest segments first, until they hold the rows asked for
    sources: list[_Raw | _Npz] = []
    have = 0
    for stem in reversed(stems):
        if last_rows is not None and have >= last_rows and sources:
            break
        sources.append(_source(stem))
        have += sources[-1].rows
    sources.reverse()
    names = list(columns) if columns is not None else sources[-1].columns
    for src in sources:
        missing = [n for n in names if n not in src.columns]
        if missing:
            raise KeyError(f"{src.path}: no column {missing[0]!r}")
    take = have if last_rows is None else min(last_rows, have)
    out = {n: np.empty(take, dtype=sources[-1].dtype(n)) for n in names}
    skip, at = have - take, 0
    for src in sources:
        start = min(skip, src.rows)
        skip -= start
        if start < src.rows:
            src.read(names, start, src.rows, out, at)
            at += src.rows - start
    return out


def read_raw(stem: str | Path) -> dict[str, np.ndarray]:
    """Columns of a (possibly unfinished) ``<stem>.f64`` by name."""
    raw = _Raw(_stem_of(stem))
    out = {n: np.empty(raw.rows, dtype="<f8") for n in raw.columns}
    raw.read(raw.columns, 0, raw.rows, out, 0)
    return out
