"""Telemetry for a week-long run: the writer rotates segments while a producer fills the
ring and another thread burns CPU, nothing is lost or doubled, each segment reads alone,
the streamed exports are np.savez's and savemat's files, the newest rows read without the
rest, a failing rotation reaches on_error, and the writer's memory does not grow with the
run. Every wait polls a condition: nothing here depends on how fast the machine is."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import textwrap
import threading
import time
import tracemalloc
import zipfile
from pathlib import Path

import numpy as np
import pytest

import plants
from rtctl.config import ConfigError, config_from_mapping
from rtctl.runtime import column_export
from rtctl.runtime.column_export import ExportBuffer, export_columns
from rtctl.runtime.telemetry import (STEM, TelemetryRing, TelemetryWriter, columns_for, load, load_meta,
                                     segment_stems)

PLANT = plants.get("cartpole")
COLUMNS = columns_for(PLANT.state_names, PLANT.n2)
NCOL = len(COLUMNS)
ROW_BYTES = 8 * NCOL
CYCLE = COLUMNS.index("cycle")


def expected_rows(first: int, stop: int) -> np.ndarray:
    """The rows the producer writes for cycles [first, stop): cycle k is k, every other cell k * NCOL + column."""
    k = np.arange(first, stop, dtype=np.float64)[:, None]
    table = k * NCOL + np.arange(NCOL, dtype=np.float64)[None, :]
    table[:, CYCLE] = k[:, 0]
    return table


def wait_for(condition, what: str, timeout_s: float = 30.0) -> None:
    """Poll ``condition`` (the machine may be slow: a generous bound, never a figure asserted)."""
    deadline = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.001)


class Producer(threading.Thread):
    """Fills the ring as fast as the writer frees it (a loop that outran the writer by a full
    ring would trip; this one waits instead), ``total`` rows of :func:`expected_rows`."""

    def __init__(self, ring: TelemetryRing, total: int, first: int = 0) -> None:
        super().__init__(name="producer", daemon=True)
        self.ring, self.total, self.first = ring, total, first
        self.abandoned = threading.Event()  # the writer failed: stop waiting for it

    def run(self) -> None:
        ring, offsets = self.ring, np.arange(NCOL, dtype=np.float64)
        for k in range(self.first, self.first + self.total):
            while ring.head - ring.tail >= ring.rows:
                if self.abandoned.is_set():
                    return
                time.sleep(0)
            row = ring.row()
            np.add(offsets, k * NCOL, out=row)
            row[CYCLE] = k
            ring.commit()


def push(ring: TelemetryRing, first: int, count: int) -> None:
    """``count`` rows from cycle ``first``, in this thread (the ring must have room)."""
    assert ring.head - ring.tail + count <= ring.rows
    for k, values in zip(range(first, first + count), expected_rows(first, first + count)):
        ring.row()[:] = values
        ring.commit()


def burn(stop: threading.Event) -> None:
    """Pure Python work: holds the GIL in slices, as a busy daemon's other threads would."""
    x = 0
    while not stop.is_set():
        for i in range(10_000):
            x ^= i


def test_rotated_many_times_under_load_every_row_once_and_each_segment_alone(tmp_path):
    total, seg_rows = 120_000, 3001  # a segment boundary falls mid-drain and mid-wrap of the 1024-row ring
    ring = TelemetryRing(COLUMNS, 1024)
    errors: list[str] = []
    writer = TelemetryWriter(ring, tmp_path / STEM, flush_s=0.002, meta={"plant": "cartpole", "rate_hz": 1000.0},
                             rotate_bytes=seg_rows * ROW_BYTES, on_error=errors.append)
    stop_burning = threading.Event()
    burner = threading.Thread(target=burn, args=(stop_burning,), daemon=True)
    burner.start()
    producer = Producer(ring, total)
    writer.start()
    producer.start()
    producer.join()
    files = writer.stop({"events": [{"cycle": 5, "text": "caught"}]})
    stop_burning.set()
    burner.join()
    assert errors == [] and writer.error is None
    n_segments = -(-total // seg_rows)
    stems = segment_stems(tmp_path)
    assert [s.name for s in stems] == [f"{STEM}-{i:06d}" for i in range(n_segments)]
    assert files["segments"] == [str(s) for s in stems] and files["npz"] == str(stems[-1]) + ".npz"
    assert not (tmp_path / f"{STEM}.f64").exists() and not list(tmp_path.glob("*.part"))
    want = expected_rows(0, total)
    first = 0
    for i, stem in enumerate(stems):
        alone = load(str(stem) + ".npz")  # each segment on its own, by its export
        rows = len(alone["cycle"])
        assert rows == (seg_rows if i < n_segments - 1 else total - seg_rows * (n_segments - 1))
        assert all(np.array_equal(alone[c], want[first:first + rows, j]) for j, c in enumerate(COLUMNS))
        raw = load(str(stem) + ".f64")  # and by its raw rows: the same
        assert all(np.array_equal(raw[c], alone[c]) for c in COLUMNS)
        meta = json.loads(Path(str(stem) + ".json").read_text())
        assert (meta["segment"], meta["first_row"], meta["rows"], meta["closed"]) == (i, first, rows, True)
        assert (meta["first_cycle"], meta["last_cycle"]) == (first, first + rows - 1)
        assert meta["columns"] == list(COLUMNS) and meta["units"]["est_x"] == "m" and meta["rate_hz"] == 1000.0
        assert ("events" in meta) == (i == n_segments - 1)  # the stop's meta goes to the last segment
        first += rows
    whole = load(tmp_path)  # the run: every segment in cycle order
    assert np.array_equal(whole["cycle"], np.arange(total))  # rows = cycles: no gap, no duplicate
    assert all(np.array_equal(whole[c], want[:, j]) for j, c in enumerate(COLUMNS))
    assert load_meta(tmp_path)["events"] == [{"cycle": 5, "text": "caught"}]


def test_a_short_run_keeps_todays_files(tmp_path):
    ring = TelemetryRing(COLUMNS, 1024)
    writer = TelemetryWriter(ring, tmp_path / STEM, meta={"plant": "cartpole"}, rotate_bytes=10_000 * ROW_BYTES,
                             rotate_s=60.0)
    writer.start()
    push(ring, 0, 700)
    files = writer.stop({"fault": None})
    assert files == {"raw": str(tmp_path / "telemetry.f64"), "npz": str(tmp_path / "telemetry.npz")}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["telemetry.f64", "telemetry.json", "telemetry.npz"]
    for path in (tmp_path, files["npz"], files["raw"], tmp_path / STEM, tmp_path / "telemetry.json"):
        log = load(path)
        assert list(log) == list(COLUMNS) and np.array_equal(log["cycle"], np.arange(700))
    meta = load_meta(tmp_path)
    assert (meta["rows"], meta["first_cycle"], meta["last_cycle"], meta["segment"]) == (700, 0, 699, 0)
    assert "fault" in meta and meta["units"]["force_cmd"] == "N"


def test_a_time_rotation_starts_a_segment_and_the_stop_leaves_no_empty_one(tmp_path):
    """rotate_s on the writer's clock (here one the test moves): a segment with no rows is
    never closed for its age, and one opened just before the stop is removed."""
    now = [0.0]
    ring = TelemetryRing(COLUMNS, 1024)
    writer = TelemetryWriter(ring, tmp_path / STEM, flush_s=0.002, rotate_s=100.0, clock=lambda: now[0])
    writer.start()
    push(ring, 0, 10)
    wait_for(lambda: ring.tail == 10, "the first rows drained")
    assert writer.segments == 1
    now[0] = 150.0
    wait_for(lambda: writer.segments == 2, "the rotation at 100 s")
    push(ring, 10, 5)
    wait_for(lambda: ring.tail == 15, "the next rows drained")
    now[0] = 200.0  # segment 1 is 50 s old: no rotation
    push(ring, 15, 1)
    wait_for(lambda: ring.tail == 16, "a row drained")
    assert writer.segments == 2
    now[0] = 260.0
    wait_for(lambda: writer.segments == 3, "the rotation at 250 s")
    now[0] = 900.0  # segment 2 is empty: never rotated for its age
    time.sleep(0.02)
    assert writer.segments == 3
    files = writer.stop()
    assert writer.error is None and len(files["segments"]) == 2  # the empty one removed
    assert [len(load(s)["cycle"]) for s in files["segments"]] == [10, 6]
    assert np.array_equal(load(tmp_path)["cycle"], np.arange(16))
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(
        f"telemetry-00000{i}{ext}" for i in (0, 1) for ext in (".f64", ".json", ".npz"))


def test_the_stop_exports_every_segment_still_owed(tmp_path):
    """Rows that cross two boundaries reach the writer only at the stop (its thread waits a
    long flush period): the final drain closes two segments, and all three get their .npz."""
    ring = TelemetryRing(COLUMNS, 1024)
    writer = TelemetryWriter(ring, tmp_path / STEM, flush_s=3600.0, rotate_bytes=100 * ROW_BYTES)
    writer.start()
    push(ring, 0, 250)
    files = writer.stop()
    assert writer.error is None and len(files["segments"]) == 3
    for i, stem in enumerate(files["segments"]):
        with np.load(stem + ".npz") as f:
            assert np.array_equal(f["cycle"], np.arange(100 * i, min(100 * i + 100, 250)))


def test_a_live_run_reads_in_order_while_segments_are_still_exporting(tmp_path):
    ring = TelemetryRing(COLUMNS, 4096)
    writer = TelemetryWriter(ring, tmp_path / STEM, flush_s=0.002, rotate_bytes=500 * ROW_BYTES)
    writer.start()
    push(ring, 0, 3700)
    wait_for(lambda: ring.tail == 3700, "the rows drained")
    live = load(tmp_path)  # closed segments (exported or not yet) and the open one's raw rows
    assert np.array_equal(live["cycle"], np.arange(3700))
    tail = load(tmp_path, last_rows=250, columns=["cycle", "est_x"])
    assert list(tail) == ["cycle", "est_x"] and np.array_equal(tail["cycle"], np.arange(3450, 3700))
    writer.stop()
    assert writer.error is None and len(segment_stems(tmp_path)) == 8


@pytest.fixture(scope="module")
def rotated_run(tmp_path_factory):
    """A run of 10,000 rows in segments of 1,500 (the last 1,000)."""
    run = tmp_path_factory.mktemp("run")
    ring = TelemetryRing(COLUMNS, 2048)
    writer = TelemetryWriter(ring, run / STEM, flush_s=0.002, rotate_bytes=1500 * ROW_BYTES)
    writer.start()
    producer = Producer(ring, 10_000)
    producer.start()
    producer.join()
    writer.stop()
    assert writer.error is None
    return run


@pytest.fixture(scope="module")
def run_variants(rotated_run, tmp_path_factory):
    """The rotated run as written, with its .npz files only, and with its raw rows only."""
    variants = {"both": rotated_run}
    for name, drop in (("npz only", ".f64"), ("raw only", ".npz")):
        run = tmp_path_factory.mktemp(name.replace(" ", "-")) / "run"
        shutil.copytree(rotated_run, run)
        for path in run.glob(f"*{drop}"):
            path.unlink()
        variants[name] = run
    return variants


@pytest.mark.parametrize("source", ["both", "npz only", "raw only"])
@pytest.mark.parametrize("n", [0, 1, 999, 1000, 1001, 4321, 10_000, 50_000])
def test_last_rows_are_the_newest_rows_across_segments(run_variants, source, n):
    run = run_variants[source]
    want = expected_rows(0, 10_000)[max(0, 10_000 - n):]
    got = load(run, last_rows=n)
    assert list(got) == list(COLUMNS) and all(np.array_equal(got[c], want[:, j]) for j, c in enumerate(COLUMNS))
    some = load(run / "telemetry-000006.npz", last_rows=n, columns=["ref", "cycle"])  # one segment: its own tail
    assert list(some) == ["ref", "cycle"] and np.array_equal(some["cycle"], np.arange(9000, 10_000)[max(0, 1000 - n):])


def test_load_refuses_what_it_cannot_read(rotated_run):
    with pytest.raises(ValueError, match="last_rows"):
        load(rotated_run, last_rows=-1)
    with pytest.raises(KeyError, match="no column 'nope'"):
        load(rotated_run, columns=["cycle", "nope"])
    with pytest.raises(FileNotFoundError, match="no telemetry"):
        load(rotated_run / "elsewhere")


def test_the_streamed_npz_and_mat_are_np_savez_and_savemat_files(tmp_path, monkeypatch):
    """Byte for byte (bar savemat's creation text) for the same rows and time stamp; with
    the zip64 limit lowered on both sides, their zip64 records too."""
    import scipy.io

    rng = np.random.default_rng(7)
    for rows, limit in ((0, None), (1, None), (4097, None), (9000, 5000)):
        if limit is not None:
            monkeypatch.setattr(zipfile, "ZIP64_LIMIT", limit)
            monkeypatch.setattr(column_export, "ZIP64_LIMIT", limit)
        table = rng.normal(size=(rows, NCOL))
        table.tofile(tmp_path / "seg.f64")
        columns = {c: table[:, j].copy() for j, c in enumerate(COLUMNS)}
        np.savez(tmp_path / "ref.npz", **columns)
        scipy.io.savemat(tmp_path / "ref.mat", columns)
        stamp = time.mktime(zipfile.ZipFile(tmp_path / "ref.npz").infolist()[0].date_time + (0, 0, -1))
        assert export_columns(tmp_path / "seg.f64", COLUMNS, {tmp_path / "out.npz": "npz", tmp_path / "out.mat": "mat"},
                              when=stamp, buffer=ExportBuffer(NCOL, 1000)) == rows
        assert (tmp_path / "out.npz").read_bytes() == (tmp_path / "ref.npz").read_bytes()
        assert (tmp_path / "out.mat").read_bytes()[116:] == (tmp_path / "ref.mat").read_bytes()[116:]
        with zipfile.ZipFile(tmp_path / "out.npz") as zf:
            assert zf.testzip() is None  # every member's CRC
        mine, theirs = scipy.io.loadmat(tmp_path / "out.mat"), scipy.io.loadmat(tmp_path / "ref.mat")
        assert all(np.array_equal(mine[c], theirs[c]) for c in COLUMNS)
    if shutil.which("unzip"):  # another reader's opinion
        done = subprocess.run(["unzip", "-tq", str(tmp_path / "out.npz")], capture_output=True, text=True)
        assert done.returncode == 0, done.stdout + done.stderr


def test_the_export_of_a_large_segment_holds_one_buffer_whatever_its_size(tmp_path):
    """tracemalloc (numpy reports its arrays to it) around the export of 20 MB and of
    80 MB of rows: the peak is the buffer and change, the same for both."""
    block = expected_rows(0, 20_000)
    peaks = {}
    for megabytes in (20, 80):
        rows = megabytes * 1_000_000 // ROW_BYTES
        with open(tmp_path / "seg.f64", "wb") as f:
            for start in range(0, rows, len(block)):
                f.write(block[:min(len(block), rows - start)].tobytes())
        buffer = ExportBuffer(NCOL)
        tracemalloc.start()
        export_columns(tmp_path / "seg.f64", COLUMNS, {tmp_path / "seg.npz": "npz", tmp_path / "seg.mat": "mat"},
                       buffer=buffer)
        peaks[megabytes] = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
        with np.load(tmp_path / "seg.npz") as f:
            assert len(f["cycle"]) == rows
    assert max(peaks.values()) < 1_000_000, peaks  # besides the 1.1 MB buffer allocated before
    assert peaks[80] < 1.5 * peaks[20] + 100_000, peaks


def test_the_writers_memory_does_not_grow_with_the_run(tmp_path):
    """The peak of what the writer thread allocates while rotating through 10 segments and
    through 40: the same, a small multiple of one ring drain."""
    peaks = {}
    for n_segments in (10, 40):
        run = tmp_path / str(n_segments)
        ring = TelemetryRing(COLUMNS, 2048)
        writer = TelemetryWriter(ring, run / STEM, flush_s=0.002, rotate_bytes=5000 * ROW_BYTES)
        tracemalloc.start()
        writer.start()
        producer = Producer(ring, 5000 * n_segments)
        producer.start()
        producer.join()
        writer.stop()
        peaks[n_segments] = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
        assert writer.error is None and len(segment_stems(run)) == n_segments
    assert peaks[40] < 1.5 * peaks[10] + 200_000, peaks
    assert max(peaks.values()) < 2_000_000, peaks


def test_the_newest_rows_of_a_large_run_cost_only_themselves(rotated_run):
    tracemalloc.start()
    tail = load(rotated_run, last_rows=500)
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    assert len(tail["cycle"]) == 500
    assert peak < 500 * ROW_BYTES + 400_000, peak  # the rows themselves and one read chunk, not the run


# -- failures -------------------------------------------------------------------------------

def _writer_that_fails(tmp_path, **kw):
    ring = TelemetryRing(COLUMNS, 1024)
    called: list[str] = []
    got = threading.Event()
    writer = TelemetryWriter(ring, tmp_path / STEM, flush_s=0.002, rotate_bytes=100 * ROW_BYTES,
                             on_error=lambda text: (called.append(text), got.set()), **kw)
    return ring, writer, called, got


def _stopped_in_time(writer, timeout_s: float = 30.0) -> dict:
    """stop() in a thread: it must return (never hang), whatever failed."""
    result: dict = {}
    thread = threading.Thread(target=lambda: result.update(files=writer.stop()), daemon=True)
    thread.start()
    thread.join(timeout_s)
    assert not thread.is_alive(), "stop() hung"
    return result["files"]


@pytest.mark.parametrize("taken", ["telemetry-000000.f64", "telemetry-000001.f64"])
def test_a_rotation_onto_a_taken_name_reaches_on_error(tmp_path, taken):
    """The first rotation renames telemetry.* to segment 0, every later one opens a new
    file: neither ever replaces a file already there."""
    (tmp_path / taken).mkdir() if taken.endswith("0.f64") else (tmp_path / taken).write_bytes(b"not ours")
    ring, writer, called, got = _writer_that_fails(tmp_path)
    writer.start()
    push(ring, 0, 250)
    assert got.wait(30.0), "on_error never came"
    assert called == [writer.error]
    assert writer.error.startswith("cannot rotate to segment ") and taken in writer.error, writer.error
    assert ("File exists" in writer.error) or ("Is a directory" in writer.error), writer.error
    files = _stopped_in_time(writer)
    assert load_meta(files["raw"])["telemetry_error"] == writer.error
    if taken.endswith("1.f64"):
        assert (tmp_path / taken).read_bytes() == b"not ours"  # someone else's file stays
        assert np.array_equal(load(tmp_path / "telemetry-000000")["cycle"], np.arange(100))  # what came before


def test_a_removed_run_directory_at_a_rotation_reaches_on_error(tmp_path):
    run = tmp_path / "run"
    ring, writer, called, got = _writer_that_fails(run)
    writer.start()
    push(ring, 0, 50)
    wait_for(lambda: ring.tail == 50, "rows drained")
    shutil.rmtree(run)
    push(ring, 50, 100)
    assert got.wait(30.0), "on_error never came"
    assert called == [writer.error] and ("removed while being written" in writer.error
                                         or "No such file or directory" in writer.error), writer.error
    _stopped_in_time(writer)


def test_a_full_disk_during_rotations_reaches_on_error(tmp_path):
    """A real ENOSPC: a 1 MiB tmpfs (root can mount one; skipped otherwise), filled by
    segments and their exports."""
    mount = tmp_path / "small"
    mount.mkdir()
    done = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=1m", "tmpfs", str(mount)], capture_output=True)
    if done.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {done.stderr.decode().strip()}")
    try:
        ring, writer, called, got = _writer_that_fails(mount)
        writer.start()
        producer = Producer(ring, 10_000)  # 2.7 MB of rows: the disk fills before the producer is done
        producer.start()
        assert got.wait(30.0), "on_error never came"
        producer.abandoned.set()
        producer.join()
        assert called == [writer.error] and "No space left on device" in writer.error, writer.error
        _stopped_in_time(writer)
        assert ring.tail < 10_000  # it stopped at the full disk
        assert not list(mount.glob("*.part")) and not list(mount.glob("*.tmp"))  # no half file left
    finally:
        subprocess.run(["umount", str(mount)], capture_output=True)


CHMOD_CHILD = textwrap.dedent("""
    import json, os, sys, threading
    sys.path.insert(0, sys.argv[2])
    from test_telemetry_rotation import COLUMNS, ROW_BYTES, STEM, push
    from rtctl.runtime.telemetry import TelemetryRing, TelemetryWriter
    if os.geteuid() == 0:
        os.setgid(65534)
        os.setuid(65534)  # root ignores permission bits: the writer runs as nobody
    run = sys.argv[1]
    ring = TelemetryRing(COLUMNS, 1024)
    got = threading.Event()
    writer = TelemetryWriter(ring, os.path.join(run, STEM), flush_s=0.002, rotate_bytes=100 * ROW_BYTES,
                             on_error=lambda text: got.set())
    writer.start()
    push(ring, 0, 50)
    while ring.tail < 50:
        pass
    print("ready", flush=True)
    sys.stdin.readline()  # the run directory is read-only now
    push(ring, 50, 100)
    came = got.wait(30.0)
    writer.stop()
    print(json.dumps({"on_error": came, "error": writer.error}), flush=True)
""")


def test_a_run_directory_made_read_only_reaches_on_error_at_the_rotation(tmp_path):
    """A real subprocess, as an unprivileged user, whose run directory loses its write
    permission: the open segment's rows still go to its file, the next segment cannot be made."""
    import tempfile

    run = Path(tempfile.mkdtemp(prefix="rtctl-chmod-"))  # under /tmp: pytest's own tmp is root's alone
    if os.geteuid() == 0:
        os.chown(run, 65534, 65534)
    path = os.pathsep.join([str(Path(__file__).parents[1]), os.environ.get("PYTHONPATH", "")])
    env = {**os.environ, "PYTHONPATH": path, "HOME": str(run)}
    child = subprocess.Popen([sys.executable, "-c", CHMOD_CHILD, str(run), str(Path(__file__).parent)],
                             stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                             env=env, cwd=run)
    try:
        assert child.stdout.readline().strip() == "ready", child.stderr.read()
        os.chmod(run, 0o555)
        child.stdin.write("go\n")
        child.stdin.flush()
        out, err = child.communicate(timeout=60)
        result = json.loads(out.strip().splitlines()[-1])
        assert result["on_error"], err
        assert result["error"].startswith("cannot rotate to segment 1") and "Permission denied" in result["error"]
        assert np.array_equal(load(run)["cycle"], np.arange(100))  # the segment it could not close is all there
    finally:
        child.kill()
        os.chmod(run, 0o755)
        shutil.rmtree(run, ignore_errors=True)


def test_rotation_keys_are_validated_naming_the_key():
    assert config_from_mapping({}).telemetry.rotate_bytes == 256_000_000
    cfg = config_from_mapping({"telemetry": {"rotate_mb": 1000, "rotate_s": 3600}})
    assert (cfg.telemetry.rotate_bytes, cfg.telemetry.rotate_s) == (1_000_000_000, 3600.0)
    for table, message in (({"rotate_mb": 0}, r"telemetry\.rotate_mb = 0 is out of range \[1, 4000\]"),
                           ({"rotate_mb": 4001}, r"telemetry\.rotate_mb = 4001 is out of range"),
                           ({"rotate_mb": 2.5}, r"telemetry\.rotate_mb must be an integer"),
                           ({"rotate_s": 5.0}, r"telemetry\.rotate_s = 5\.0: 0 \(off\) or at least 60 s"),
                           ({"rotate_s": -1.0}, r"telemetry\.rotate_s = -1\.0 is out of range"),
                           ({"rotate_s": "1h"}, r"telemetry\.rotate_s must be a number")):
        with pytest.raises(ConfigError, match=message):
            config_from_mapping({"telemetry": table})


def test_the_writer_refuses_a_rotation_smaller_than_a_row(tmp_path):
    with pytest.raises(ValueError, match="rotate_bytes"):
        TelemetryWriter(TelemetryRing(COLUMNS, 1024), tmp_path / STEM, rotate_bytes=ROW_BYTES - 1)
