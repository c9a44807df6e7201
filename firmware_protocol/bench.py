"""Per-cycle cost of the protocol hot path: encode COMMAND + decode SENSOR (and SYNC apart).

One "cycle" is what the host does per tick on the wire side: build and
encode this tick's COMMAND and decode the SENSOR that answered the SYNC.
Paths measured:

* ``can``: ``encode_can`` + ``decode_can`` (python-can frames, cantools: the
  library path every message but the cycle's takes);
* ``serial``: ``encode_serial`` + ``SerialStreamDecoder.feed`` (CRC + COBS, cantools);
* ``can_cycle``: the loop's own per-cycle CAN path: ``njit_frames``' payload
  coders (signals in one compiled call each way) and the python-can frame;
* ``serial_cycle``: the loop's own per-cycle serial path: ``njit_frames``
  (CRC + COBS + signals in one compiled call each way);
* ``can_sync`` / ``serial_sync``: the cycle's other message, the loop's SYNC
  (``SyncFrameWriter``: the data bytes and the python-can frame / the wire frame);
* ``cantools_direct``: bare ``Message.encode``/``decode`` on dicts and bytes,
  no frames and no dataclasses: the baseline the ratios refer to.

The garbage collector is disabled while timing, as the real-time loop does;
otherwise a collection pause lands in the p99.
"""

from __future__ import annotations

import gc
import platform
import statistics
import time
from typing import Any, Callable

from .can_codec import decode_can, encode_can
from .dbc import dbc_message
from .messages import Command, DriverState, Sensor, Sync
from .serial_framing import SerialStreamDecoder, encode_serial

BUDGET_P99_US = 20.0
BASELINE = "cantools_direct"
_WARMUP_CYCLES = 1000

_SENSOR = Sensor(cycle=1234, cart_counts=-12000, pend_counts=1024, driver_time_us=3071,
                 state=DriverState.ENABLED, command_missed=False, watchdog_armed=True)


def _can_cycle() -> Callable[[int], Any]:
    frame = encode_can(_SENSOR)

    def cycle(k: int) -> Any:
        encode_can(Command(cycle=k & 0xFFFF, force=1.234))
        return decode_can(frame)

    return cycle


def _serial_cycle() -> Callable[[int], Any]:
    wire = encode_serial(_SENSOR)
    decoder = SerialStreamDecoder()

    def cycle(k: int) -> Any:
        encode_serial(Command(cycle=k & 0xFFFF, force=1.234))
        return decoder.feed(wire)

    return cycle


def _can_compiled_cycle() -> Callable[[int], Any]:
    """The control loop's CAN route: the SENSOR's data bytes and the COMMAND's, each in one
    compiled call (the decision makes both inside its own call)."""
    import numpy as np
    from numba import types

    from .can_codec import can_frame
    from .njit_frames import command_payload_of, command_plan, entry_point, sensor_from_payload, sensor_plan

    frame = encode_can(_SENSOR)
    command_id = encode_can(Command(cycle=0, force=0.0)).arbitration_id
    swork, cwork = sensor_plan(0), command_plan(0)
    out = np.zeros(8, dtype=np.uint8)
    view = memoryview(out)
    i64, f64, u8 = (types.Array(t, 1, "C") for t in (types.int64, types.float64, types.uint8))
    decode = entry_point(sensor_from_payload, (types.ByteArray(types.uint8, 1, "C"), i64))
    encode = entry_point(command_payload_of, (f64, types.int64, types.float64, u8))

    def cycle(k: int) -> Any:
        n = encode(cwork, k & 0xFFFF, 1.234, out)
        can_frame(command_id, view[:n])
        return decode(frame.data, swork)

    return cycle


def _serial_compiled_cycle() -> Callable[[int], Any]:
    from .njit_frames import CommandFrameWriter, SensorFrameReader

    wire = encode_serial(_SENSOR)
    reader, writer = SensorFrameReader(0), CommandFrameWriter(0)

    def cycle(k: int) -> Any:
        writer.frame(k & 0xFFFF, 1.234)
        return reader.read(wire)

    return cycle


def _cantools_direct_cycle() -> Callable[[int], Any]:
    command, sensor = dbc_message("COMMAND"), dbc_message("SENSOR")
    data = encode_can(_SENSOR).data

    def cycle(k: int) -> Any:
        command.encode({"cycle": k & 0xFFFF, "force": 1.234})
        return sensor.decode(data, decode_choices=False)

    return cycle


def _can_sync() -> Callable[[int], Any]:
    from .can_codec import can_frame
    from .njit_frames import SyncFrameWriter

    writer = SyncFrameWriter(0)
    sync_id = encode_can(Sync(cycle=0)).arbitration_id
    return lambda k: can_frame(sync_id, writer.payload(k & 0xFFFF))


def _serial_sync() -> Callable[[int], Any]:
    from .njit_frames import SyncFrameWriter

    writer = SyncFrameWriter(0)
    return lambda k: writer.frame(k & 0xFFFF)


_PATHS: dict[str, Callable[[], Callable[[int], Any]]] = {
    "can": _can_cycle,
    "serial": _serial_cycle,
    "can_cycle": _can_compiled_cycle,
    "serial_cycle": _serial_compiled_cycle,
    "can_sync": _can_sync,
    "serial_sync": _serial_sync,
    BASELINE: _cantools_direct_cycle,
}


def _time_cycles(cycle: Callable[[int], Any], cycles: int) -> list[float]:
    clock = time.perf_counter_ns
    for k in range(_WARMUP_CYCLES):
        cycle(k)
    samples = []
    for k in range(cycles):
        start = clock()
        cycle(k)
        samples.append((clock() - start) / 1000.0)
    return samples


def run_protocol_bench(cycles: int = 20000) -> dict:
    """Time ``cycles`` cycles of every path; return medians and p99s in microseconds.

    Result: ``{"cycles", "budget_p99_us", "baseline", "python", "gc_disabled",
    "paths": {name: {"median_us", "p99_us", "ratio_to_baseline", "within_budget"}}}``
    where ``ratio_to_baseline`` compares medians.
    """
    if cycles < 100:
        raise ValueError("need at least 100 cycles for a p99")
    was_enabled = gc.isenabled()
    gc.collect()
    gc.disable()
    try:
        raw = {name: _time_cycles(factory(), cycles) for name, factory in _PATHS.items()}
    finally:
        if was_enabled:
            gc.enable()
    paths = {}
    for name, samples in raw.items():
        paths[name] = {
            "median_us": statistics.median(samples),
            "p99_us": statistics.quantiles(samples, n=100)[98],
        }
    baseline_median = paths[BASELINE]["median_us"]
    for stats in paths.values():
        stats["ratio_to_baseline"] = stats["median_us"] / baseline_median
        stats["within_budget"] = stats["p99_us"] <= BUDGET_P99_US
    return {
        "cycles": cycles,
        "budget_p99_us": BUDGET_P99_US,
        "baseline": BASELINE,
        "python": platform.python_version(),
        "gc_disabled": True,
        "paths": paths,
    }


def format_protocol_bench(result: dict) -> str:
    """Human-readable table of a :func:`run_protocol_bench` result."""
    lines = [
        f"protocol hot path: encode COMMAND + decode SENSOR (*_sync: encode SYNC), {result['cycles']} cycles, "
        f"Python {result['python']}, gc disabled",
        f"{'path':<22}{'median us':>10}{'p99 us':>10}{'x ' + result['baseline']:>22}  p99 <= {result['budget_p99_us']:g} us",
    ]
    for name, stats in result["paths"].items():
        lines.append(
            f"{name:<22}{stats['median_us']:>10.2f}{stats['p99_us']:>10.2f}"
            f"{stats['ratio_to_baseline']:>22.2f}  {'yes' if stats['within_budget'] else 'NO'}"
        )
    return "\n".join(lines)


if __name__ == "__main__":
    print(format_protocol_bench(run_protocol_bench()))
