"""The figures docs/telemetry.md quotes, measured on this machine:

    .venv/bin/python tests/telemetry_figures.py [SEGMENT_MB ...]

1. a segment's export (.npz) at each size: wall and CPU time, and the peak memory it
   allocates (tracemalloc), beside the old export (the whole segment read, then np.savez);
2. the writer's lag behind a producer 20x faster than a 1 kHz loop (waking each 1 ms and
   sleeping between, as the loop does), while segments rotate and export: the ring rows it
   needs, against ``telemetry.ring_rows``;
3. the stop's summary read, ``load(run, last_rows=600 s at 1 kHz)``, from a run of many
   segments: time and peak memory.

Scratch files go to a temporary directory on the disk the runs would use (/tmp here).
"""

from __future__ import annotations

import json
import sys
import tempfile
import threading
import time
import tracemalloc
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import plants  # noqa: E402
from rtctl.runtime.column_export import export_columns  # noqa: E402
from rtctl.runtime.telemetry import STEM, TelemetryRing, TelemetryWriter, columns_for, load, read_raw  # noqa: E402

PLANT = plants.get("cartpole")
COLUMNS = columns_for(PLANT.state_names, PLANT.n2)
ROW_BYTES = 8 * len(COLUMNS)


def write_raw(path: Path, megabytes: float) -> int:
    rows = int(megabytes * 1_000_000) // ROW_BYTES
    block = np.random.default_rng(0).normal(size=(50_000, len(COLUMNS)))
    with open(path, "wb") as f:
        for start in range(0, rows, len(block)):
            f.write(block[:min(len(block), rows - start)].tobytes())
    return rows


def export_figures(scratch: Path, sizes: list[float]) -> None:
    print("1. a segment's export to .npz (fsynced)")
    for mb in sizes:
        raw = scratch / "seg.f64"
        write_raw(raw, mb)
        (scratch / "seg.json").write_text(json.dumps({"columns": list(COLUMNS)}))
        tracemalloc.start()
        wall, cpu = time.perf_counter(), time.process_time()
        export_columns(raw, COLUMNS, {scratch / "seg.npz": "npz"})
        wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
        peak = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
        line = f"   {mb:7.0f} MB: streamed {wall:5.2f} s wall, {cpu:5.2f} s CPU, peak {peak / 1e6:6.2f} MB"
        if mb <= 256:  # the old way holds the segment twice over: only where that fits comfortably
            tracemalloc.start()
            wall = time.perf_counter()
            np.savez(scratch / "old.npz", **read_raw(raw.with_suffix("")))
            wall = time.perf_counter() - wall
            old_peak = tracemalloc.get_traced_memory()[1]
            tracemalloc.stop()
            line += f"; read whole + np.savez {wall:5.2f} s, peak {old_peak / 1e6:7.1f} MB"
        print(line)
        for p in scratch.glob("*"):
            p.unlink()


def lag_figures(scratch: Path) -> None:
    rate, seconds, rotate_mb = 20_000, 15, 16
    print(f"2. the writer's lag: {rate} rows/s ({rate // 1000} rows a 1 ms wake, sleeping between as the loop "
          f"does) for {seconds} s, {rotate_mb} MB segments exported between drains")
    ring = TelemetryRing(COLUMNS, 1 << 20)
    writer = TelemetryWriter(ring, scratch / "lag" / STEM, rotate_bytes=rotate_mb * 1_000_000)
    lag = [0]

    def produce() -> None:
        per_wake, t0 = rate // 1000, time.perf_counter()
        for wake in range(1000 * seconds):
            left = t0 + (wake + 1) * 1e-3 - time.perf_counter()
            if left > 0:
                time.sleep(left)
            for j in range(per_wake):
                ring.row()[0] = wake * per_wake + j
                ring.commit()
            lag[0] = max(lag[0], ring.head - ring.tail)

    writer.start()
    producer = threading.Thread(target=produce)
    producer.start()
    producer.join()
    files = writer.stop()
    print(f"   {len(files.get('segments', [1]))} segments; the most rows waiting in the ring: {lag[0]} "
          f"({lag[0] / rate * 1e3:.0f} ms of rows; the default ring_rows = 65536 is 65 s at 1 kHz)")


def summary_figures(scratch: Path) -> None:
    segments, seg_mb, window = 12, 32, 600_000
    print(f"3. load(run, last_rows={window}) from {segments} segments of {seg_mb} MB")
    run = scratch / "run"
    run.mkdir()
    rows = write_raw(run / "telemetry-000000.f64", seg_mb)
    meta = (run / "telemetry-000000.json")
    meta.write_text(json.dumps({"columns": list(COLUMNS)}))
    for i in range(1, segments):
        (run / f"telemetry-{i:06d}.f64").hardlink_to(run / "telemetry-000000.f64")
        (run / f"telemetry-{i:06d}.json").write_text(meta.read_text())
    tracemalloc.start()
    wall = time.perf_counter()
    tail = load(run, last_rows=window)
    wall = time.perf_counter() - wall
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    print(f"   {len(tail['cycle'])} rows of {rows * segments}: {wall:.2f} s, peak {peak / 1e6:.1f} MB "
          f"(the rows themselves: {window * ROW_BYTES / 1e6:.1f} MB)")


def main() -> None:
    sizes = [float(a) for a in sys.argv[1:]] or [64.0, 256.0, 1000.0]
    with tempfile.TemporaryDirectory(prefix="rtctl-telemetry-figures-", dir="/tmp") as scratch:
        export_figures(Path(scratch), sizes)
        lag_figures(Path(scratch))
        summary_figures(Path(scratch))


if __name__ == "__main__":
    main()
