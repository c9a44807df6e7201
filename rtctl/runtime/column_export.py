"""A segment's row-major telemetry (``.f64``) rewritten as one array per column (``.npz``,
``.mat``) in one pass through a fixed buffer, whatever the segment's size.

Both formats store each column contiguously; the raw stream stores rows. Holding a
segment in memory to transpose it would cost its size in RAM, locked under mlockall. Here
every column's size is known before the first byte (rows x 8), so each output's layout is
computed up front and every chunk of rows read is scattered to its columns' places with
``pwrite``; the headers that depend on the data (the zip's CRCs) are written last. No
mmap (under ``mlockall(MCL_FUTURE)`` a mapping is locked too): reads into one
preallocated buffer, writes from it.

The files are byte for byte what ``np.savez`` and ``scipy.io.savemat`` write for the same
columns (bar their time stamps), so every reader of those reads these.
"""

from __future__ import annotations

import io
import os
import struct
import time
import zlib
from pathlib import Path
from typing import Callable, Mapping, Protocol, Sequence

import numpy as np

CHUNK_ROWS = 4096  # rows read at a time: 1.1 MB of buffer for the rig's 34 columns
ITEM = 8  # float64

# The zip format as Python's zipfile writes it (np.savez's writer): ZIP_STORED members, each
# local header with a zip64 extra (numpy asks for force_zip64), the central directory in
# zip64 only where a size or an offset passes zipfile's limit. Names as in APPNOTE.TXT.
ZIP64_LIMIT = (1 << 31) - 1
ZIP_FILECOUNT_LIMIT = (1 << 16) - 1
_LOCAL = struct.Struct("<4s2B4HL2L2H")
_CENTRAL = struct.Struct("<4s4B4HL2L5H2L")
_END = struct.Struct("<4s4H2LH")
_END64 = struct.Struct("<4sQ2H2L4Q")
_END64_LOCATOR = struct.Struct("<4sLQL")
_DEFAULT_VERSION, _ZIP64_VERSION, _UNIX = 20, 45, 3
_EXTERNAL_ATTR = 0o600 << 16

# MAT-file level 5 (scipy.io.savemat's default: uncompressed, 1-D arrays as 1 x N rows)
_MI_INT8, _MI_INT32, _MI_UINT32, _MI_DOUBLE, _MI_MATRIX = 1, 5, 6, 9, 14
_MX_DOUBLE_CLASS = 6
_MAT_HEADER_TEXT = 116


class ExportBuffer:
    """The one buffer an export reads rows into, and the column it gathers from them;
    allocated once (a writer keeps one for the whole run)."""

    def __init__(self, n_columns: int, chunk_rows: int = CHUNK_ROWS) -> None:
        self.rows = np.zeros((chunk_rows, n_columns), dtype="<f8")
        self.column = np.zeros(chunk_rows, dtype="<f8")

    @property
    def nbytes(self) -> int:
        return self.rows.nbytes + self.column.nbytes


class _Layout(Protocol):
    data_offsets: list[int]

    def add(self, index: int, data: memoryview) -> None: ...

    def headers(self) -> list[tuple[int, bytes]]: ...


def _dos_time(date_time: tuple[int, ...]) -> tuple[int, int]:
    y, mo, d, h, mi, s = date_time[:6]
    return (y - 1980) << 9 | mo << 5 | d, h << 11 | mi << 5 | s // 2


def npy_header(rows: int) -> bytes:
    """The .npy header numpy writes for a 1-D little-endian float64 array of ``rows``."""
    out = io.BytesIO()
    np.lib.format.write_array_header_1_0(out, {"descr": "<f8", "fortran_order": False, "shape": (rows,)})
    return out.getvalue()


class NpzLayout:
    """Where each column of an ``.npz`` goes and the headers around them, as np.savez lays them out."""

    def __init__(self, names: Sequence[str], rows: int, date_time: tuple[int, ...]) -> None:
        self.names = [f"{n}.npy".encode("ascii") for n in names]
        self.header = npy_header(rows)
        self.size = len(self.header) + rows * ITEM  # each member's bytes
        self.date, self.time = _dos_time(date_time)
        self.crcs = [zlib.crc32(self.header)] * len(self.names)
        self.offsets: list[int] = []  # each member's local header
        self.data_offsets: list[int] = []
        at = 0
        for name in self.names:
            self.offsets.append(at)
            at += _LOCAL.size + len(name) + 20  # the zip64 extra: 2 + 2 + 8 + 8
            self.data_offsets.append(at + len(self.header))
            at += self.size
        self.central_at = at

    def add(self, index: int, data: memoryview) -> None:
        self.crcs[index] = zlib.crc32(data, self.crcs[index])

    def headers(self) -> list[tuple[int, bytes]]:
        """(offset, bytes) of every local header and npy header, then the central directory and its end."""
        out: list[tuple[int, bytes]] = []
        central = bytearray()
        for name, offset, crc in zip(self.names, self.offsets, self.crcs):
            extra = struct.pack("<HHQQ", 1, 16, self.size, self.size)
            local = _LOCAL.pack(b"PK\x03\x04", _ZIP64_VERSION, 0, 0, 0, self.time, self.date, crc,
                                0xFFFFFFFF, 0xFFFFFFFF, len(name), len(extra))
            out.append((offset, local + name + extra + self.header))
            central += self._central_entry(name, offset, crc)
        count, size, at = len(self.names), len(central), self.central_at
        if count > ZIP_FILECOUNT_LIMIT or at > ZIP64_LIMIT or size > ZIP64_LIMIT:
            central += _END64.pack(b"PK\x06\x06", 44, 45, 45, 0, 0, count, count, size, at)
            central += _END64_LOCATOR.pack(b"PK\x06\x07", 0, at + size, 1)
            count, size, at = min(count, 0xFFFF), min(size, 0xFFFFFFFF), min(at, 0xFFFFFFFF)
        central += _END.pack(b"PK\x05\x06", 0, 0, count, count, size, at, 0)
        out.append((self.central_at, bytes(central)))
        return out

    def _central_entry(self, name: bytes, offset: int, crc: int) -> bytes:
        big: list[int] = []
        size = header_offset = 0
        if self.size > ZIP64_LIMIT:
            big += [self.size, self.size]
            size = 0xFFFFFFFF
        else:
            size = self.size
        if offset > ZIP64_LIMIT:
            big.append(offset)
            header_offset = 0xFFFFFFFF
        else:
            header_offset = offset
        extra = struct.pack("<HH" + "Q" * len(big), 1, 8 * len(big), *big) if big else b""
        # zipfile raised the member's versions to zip64's when it wrote the local header
        entry = _CENTRAL.pack(b"PK\x01\x02", _ZIP64_VERSION, _UNIX, _ZIP64_VERSION, 0, 0, 0, self.time, self.date,
                              crc, size, size, len(name), len(extra), 0, 0, 0, _EXTERNAL_ATTR, header_offset)
        return entry + name + extra


def _mat_element(mdtype: int, data: bytes) -> bytes:
    """A MAT data element: the small form (tag and data in 8 bytes) up to 4 bytes, else tag + data padded to 8."""
    if len(data) <= 4:
        return struct.pack("<I", (len(data) << 16) + mdtype) + data.ljust(4, b"\0")
    return struct.pack("<II", mdtype, len(data)) + data + b"\0" * (-len(data) % 8)


class MatLayout:
    """Where each column of a ``.mat`` (level 5, 1 x N doubles) goes and its headers, as
    scipy.io.savemat writes them."""

    def __init__(self, names: Sequence[str], rows: int, created: str) -> None:
        self.rows = rows
        text = f"MATLAB 5.0 MAT-file Platform: {os.name}, Created on: {created}".encode("ascii")
        self.file_header = text[:_MAT_HEADER_TEXT].ljust(_MAT_HEADER_TEXT, b" ") + b"\0" * 8 + \
            struct.pack("<H", 0x0100) + b"IM"
        dims = (1, rows) if rows else (0, 0)  # scipy's matdims: an empty 1-D array is 0 x 0
        data_tag = _mat_element(_MI_DOUBLE, b"") if rows == 0 else struct.pack("<II", _MI_DOUBLE, rows * ITEM)
        self.variables: list[tuple[int, bytes]] = []
        self.data_offsets: list[int] = []
        at = len(self.file_header)
        for name in names:
            body = (struct.pack("<IIII", _MI_UINT32, 8, _MX_DOUBLE_CLASS, 0)
                    + _mat_element(_MI_INT32, struct.pack("<ii", *dims))
                    + _mat_element(_MI_INT8, name.encode("latin1")) + data_tag)
            length = len(body) + rows * ITEM
            if length >= 1 << 32:
                raise ValueError(f"column {name!r} is too large for a MAT-file level 5 ({rows} rows)")
            head = struct.pack("<II", _MI_MATRIX, length) + body
            self.variables.append((at, head))
            self.data_offsets.append(at + len(head))
            at += len(head) + rows * ITEM

    def add(self, index: int, data: memoryview) -> None:
        """Nothing to sum: a MAT-file has no checksum."""

    def headers(self) -> list[tuple[int, bytes]]:
        return [(0, self.file_header), *self.variables]


def _pwrite_all(fd: int, data: memoryview | bytes, offset: int) -> None:
    view = memoryview(data).cast("B")
    while view.nbytes:
        done = os.pwrite(fd, view, offset)
        view, offset = view[done:], offset + done


def read_exactly(f, out: np.ndarray, short: str) -> None:
    """Fill ``out`` from the binary file ``f`` (readinto, no copy); ValueError(``short``)
    if the file ends first."""
    view = memoryview(out).cast("B")
    while view.nbytes:
        got = f.readinto(view)
        if not got:
            raise ValueError(short)
        view = view[got:]


def export_columns(raw: str | Path, names: Sequence[str], targets: Mapping[str | Path, str], *,
                   buffer: ExportBuffer | None = None, between: Callable[[], None] | None = None,
                   when: float | None = None) -> int:
    """Write the whole rows of ``raw`` (little-endian float64, ``len(names)`` a row) to each
    target, ``{path: "npz" | "mat"}``, one array per column; the number of rows.

    Each target is written as ``<path>.part``, fsynced, then renamed to ``<path>``: a file of
    that name is complete. ``between()`` runs after each chunk (a writer drains its ring
    there). ``when`` (seconds since the epoch) is the time stamp written; now if None. An
    OSError leaves no ``.part`` behind."""
    buffer = buffer or ExportBuffer(len(names))
    if buffer.rows.shape[1] != len(names):
        raise ValueError(f"the buffer holds {buffer.rows.shape[1]} columns, the segment has {len(names)}")
    stamp = time.time() if when is None else when
    rows = os.path.getsize(raw) // (ITEM * len(names))
    layouts: list[tuple[Path, _Layout]] = []
    for path, kind in targets.items():
        if kind == "npz":
            layouts.append((Path(path), NpzLayout(names, rows, time.localtime(stamp)[:6])))
        elif kind == "mat":
            layouts.append((Path(path), MatLayout(names, rows, time.asctime(time.localtime(stamp)))))
        else:
            raise ValueError(f"unknown export format {kind!r} (npz or mat)")
    fds: list[int] = []
    parts = [path.with_name(path.name + ".part") for path, _ in layouts]
    try:
        for part in parts:
            fds.append(os.open(part, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644))
        with open(raw, "rb") as f:
            for start in range(0, rows, len(buffer.rows)):
                count = min(len(buffer.rows), rows - start)
                chunk, column = buffer.rows[:count], buffer.column[:count]
                read_exactly(f, chunk, f"{f.name} ended early (it shrank while being exported)")
                for i in range(len(names)):
                    np.copyto(column, chunk[:, i])
                    data = memoryview(column).cast("B")
                    for fd, (_, layout) in zip(fds, layouts):
                        _pwrite_all(fd, data, layout.data_offsets[i] + start * ITEM)
                        layout.add(i, data)
                if between is not None:
                    between()
        for fd, (_, layout) in zip(fds, layouts):
            for offset, head in layout.headers():
                _pwrite_all(fd, head, offset)
            os.fsync(fd)
        for fd in fds:
            os.close(fd)
        fds.clear()
        for part, (path, _) in zip(parts, layouts):
            os.replace(part, path)
    except BaseException:
        for fd in fds:
            os.close(fd)
        for part in parts:
            try:
                part.unlink(missing_ok=True)
            except OSError:
                pass  # the directory itself may be gone: nothing left to clean
        raise
    return rows
