"""The C driver core under AddressSanitizer and UndefinedBehaviorSanitizer.

``firmware_protocol/c/host/fuzz_main.c`` replays the committed corpus
(tests/data/c_driver_corpus/: the differential test's sequences as scripts, edge
cases, and raw byte streams for the serial deframer) through the core, built with
``-fsanitize=address,undefined -fno-sanitize-recover=all``; any report, or a broken
invariant (faults exactly in FAULT, driven only while ENABLED, the force within its
clamp), fails. Regenerate the corpus with
``python -c "from tests.test_c_driver_sanitizers import write_corpus; write_corpus()"``.
"""

from __future__ import annotations

import random
import shutil
import struct
import subprocess
from pathlib import Path

import pytest

from firmware_protocol.c_build import HOST_DIR, CBuildError, build_executable
from firmware_protocol.serial_framing import serial_frame
from tests.test_c_driver_differential import random_case

CORPUS = Path(__file__).parent / "data" / "c_driver_corpus"


def script_of(case) -> bytes:
    """A differential-test case as a fuzz_main script."""
    out = bytearray([case.node_id]) + struct.pack("<I", case.start_us % (1 << 32))
    causes = 0
    for step in case.steps:
        kind = step[0]
        if kind == "frame":
            out += b"F" + struct.pack("<HB", step[1], len(step[2])) + step[2]
        elif kind == "advance":
            out += b"T" + struct.pack("<I", step[1])
        elif kind == "counts":
            out += b"K" + struct.pack("<ii", step[1], step[2])
        elif kind == "estop":
            out += b"E" + bytes([step[1]])
        elif kind == "cause":
            causes = (causes | step[1]) if step[2] else (causes & ~step[1])
            out += b"C" + struct.pack("<H", causes)
        elif kind == "latch":
            out += b"L" + struct.pack("<H", step[1])
        elif kind == "power":
            out += b"P" + struct.pack("<Hh", step[1], step[2])
        elif kind == "reboot":
            out += b"R"
    return bytes(out)


def serial_stream(rng: random.Random, node: int) -> bytes:
    """Wire bytes: good frames for the node, torn, corrupted, oversize and empty ones."""
    out = bytearray([node]) + struct.pack("<I", rng.randrange(1 << 32))
    for _ in range(rng.randint(1, 12)):
        cmd = rng.choice((1, 3, 5, 7, 0, 6, 10, 2, 31))
        length = rng.randint(0, 8)
        wire = bytearray(serial_frame(((node << 5) | cmd).to_bytes(2, "little"),
                                      bytes(rng.randrange(256) for _ in range(length))))
        r = rng.random()
        if r < 0.2:
            wire[rng.randrange(len(wire))] ^= rng.randint(1, 255)
        elif r < 0.3:
            wire = wire[: rng.randrange(len(wire))]
        elif r < 0.4:
            wire = bytearray(rng.randint(1, 255) for _ in range(rng.randint(14, 40)))
        elif r < 0.45:
            wire = bytearray(b"\x00\x00\x00")
        while wire:
            chunk, wire = wire[:255], wire[255:]
            out += b"S" + bytes([len(chunk)]) + chunk
        if rng.random() < 0.3:
            out += b"T" + struct.pack("<I", rng.choice((1000, 20_000, 100_000, 1_000_000)))
    return bytes(out)


EDGE_CASES: dict[str, bytes] = {
    "empty": b"",
    "header-only": b"\x00\x00\x00\x00\x00",
    "frame-longer-than-8": b"\x00\x00\x00\x00\x00" + b"F\x03\x00\xff" + bytes(255),
    "truncated-frame": b"\x00\x00\x00\x00\x00F\x01\x00\x08\x01",
    "clock-wrap-while-enabled": b"\x00\xf0\xff\xff\xff" + b"F\x07\x00\x02\x01\x02" + b"F\x05\x00\x01\x01"
                                + b"".join(b"F\x01\x00\x02" + struct.pack("<H", k) + b"F\x03\x00\x04"
                                           + struct.pack("<Hh", k, 16500) + b"T\xe8\x03\x00\x00" for k in range(40)),
    "late-poll-hours": b"\x00\x00\x00\x00\x00T\xff\xff\xff\x7fT\xff\xff\xff\xff",
    "every-fault-bit": b"\x00\x00\x00\x00\x00" + b"".join(b"L" + struct.pack("<H", 1 << b) for b in range(16)),
    "latch-nothing": b"\x00\x00\x00\x00\x00L\x00\x00L\x00\xfc",
    "oversize-serial": b"\x00\x00\x00\x00\x00S\xff" + bytes([0x55] * 255) + b"S\x01\x00",
}


def write_corpus(directory: Path = CORPUS, cases: int = 260, streams: int = 60) -> None:
    """Write the corpus: differential cases, serial streams, the edge cases."""
    directory.mkdir(parents=True, exist_ok=True)
    for old in directory.glob("*.bin"):
        old.unlink()
    for seed in range(cases):
        (directory / f"case-{seed:04d}.bin").write_bytes(script_of(random_case(seed)))
    rng = random.Random("c-driver-serial")
    for index in range(streams):
        (directory / f"serial-{index:03d}.bin").write_bytes(serial_stream(rng, rng.choice((0, 1, 63))))
    for name, data in EDGE_CASES.items():
        (directory / f"edge-{name}.bin").write_bytes(data)


def _sanitized() -> Path:
    if shutil.which("cc") is None:
        pytest.skip("no C compiler (cc)")
    try:
        return build_executable(HOST_DIR / "fuzz_main.c")
    except CBuildError as exc:
        if "sanitize" in str(exc) or "asan" in str(exc).lower() or "ubsan" in str(exc).lower():
            pytest.skip(f"the compiler lacks the sanitizers: {str(exc).splitlines()[-1]}")
        raise


def test_the_corpus_is_there():
    files = sorted(CORPUS.glob("*.bin"))
    assert len(files) >= 300 and any(f.name.startswith("serial-") for f in files)


def test_the_corpus_runs_clean_under_the_sanitizers():
    binary = _sanitized()
    files = sorted(str(f) for f in CORPUS.glob("*.bin"))
    result = subprocess.run([str(binary), *files], capture_output=True, text=True, timeout=600,
                            env={"ASAN_OPTIONS": "detect_leaks=1:abort_on_error=1",
                                 "UBSAN_OPTIONS": "print_stacktrace=1:halt_on_error=1", "PATH": "/usr/bin:/bin"})
    assert result.returncode == 0 and "runtime error" not in result.stderr and "ERROR:" not in result.stderr, \
        result.stderr[-3000:]
    assert result.stdout.strip() == f"{len(files)} scripts"


def test_a_script_the_harness_cannot_read_is_an_error_not_a_pass(tmp_path):
    binary = _sanitized()
    bad = tmp_path / "missing.bin"
    result = subprocess.run([str(binary), str(bad)], capture_output=True, text=True, timeout=60)
    assert result.returncode == 2  # a file it cannot read is an error, not a pass
