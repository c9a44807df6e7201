"""The Nucleo-F446RE firmware cross-compiles with the real core, fits the chip, boots from a
valid vector table, links no heap or stdio, and its cycle budget is computed from the disassembly."""

from __future__ import annotations

import struct
import subprocess

import pytest

from firmware_protocol.boards import INSTALL_HINT, ToolchainMissing, board_named, find_toolchain
from firmware_protocol.boards.__main__ import main as boards_main
from firmware_protocol.boards.size_report import parse_berkeley
from firmware_protocol.boards.targets import CORE_DIR, NUCLEO_F446RE

try:
    TOOLS = find_toolchain()
    NO_TOOLCHAIN = ""
except ToolchainMissing as exc:
    TOOLS = None
    NO_TOOLCHAIN = str(exc)
needs_toolchain = pytest.mark.skipif(TOOLS is None, reason=f"no cross compiler: {NO_TOOLCHAIN}")

FORBIDDEN = {"malloc", "free", "calloc", "realloc", "_malloc_r", "_free_r", "_sbrk", "_sbrk_r",
             "printf", "puts", "putchar", "getchar", "fputs", "fwrite", "fread", "scanf", "sprintf",
             "_write", "_read", "_write_r", "_read_r", "__sinit", "_fflush_r"}


@pytest.fixture(scope="module", params=["serial", "can"])
def built(request, tmp_path_factory):
    if TOOLS is None:
        pytest.skip(f"no cross compiler: {NO_TOOLCHAIN}")
    from firmware_protocol.boards.build import build

    return build(NUCLEO_F446RE, link=request.param, node_id=1,
                 out_dir=tmp_path_factory.mktemp(f"fw-{request.param}"), toolchain=TOOLS)


def _symbols(elf) -> dict[str, int]:
    out = subprocess.run([str(TOOLS.nm), str(elf)], capture_output=True, text=True, check=True).stdout
    symbols = {}
    for line in out.splitlines():
        parts = line.split()
        if len(parts) == 3:
            symbols[parts[2]] = int(parts[0], 16)
    return symbols


@needs_toolchain
def test_it_links_the_real_core_and_fits_the_chip(built):
    for artefact in (built.elf, built.bin, built.hex):
        assert artefact.stat().st_size > 0
    size = built.size
    assert 0 < size.flash_used < NUCLEO_F446RE.flash_bytes
    assert 0 < size.ram_used < NUCLEO_F446RE.ram_bytes
    assert built.bin.stat().st_size <= NUCLEO_F446RE.flash_bytes
    symbols = _symbols(built.elf)
    for entry in ("driver_init", "driver_on_frame", "driver_poll", "driver_latch"):
        assert entry in symbols, f"{entry} not linked"
    # the core compiled is the repository's, and no stand-in is left in the board directory
    assert (CORE_DIR / "driver.c").exists()
    assert not list(NUCLEO_F446RE.directory.rglob("driver.c"))
    assert str(CORE_DIR / "driver.c") in [str(p) for p in NUCLEO_F446RE.sources(built.link)]


@needs_toolchain
def test_vector_table_at_flash_start_with_a_thumb_reset_handler(built):
    symbols = _symbols(built.elf)
    assert symbols["vector_table"] == NUCLEO_F446RE.flash_origin
    initial_sp, reset = struct.unpack("<II", built.bin.read_bytes()[:8])
    assert initial_sp == NUCLEO_F446RE.ram_origin + NUCLEO_F446RE.ram_bytes
    assert reset & 1 == 1, "the reset vector must have the thumb bit set"
    assert reset & ~1 == symbols["Reset_Handler"]
    assert NUCLEO_F446RE.flash_origin <= reset < NUCLEO_F446RE.flash_origin + built.size.flash_used


@needs_toolchain
def test_no_heap_and_no_blocking_stdio_linked(built):
    linked = FORBIDDEN & set(_symbols(built.elf))
    assert not linked, f"linked: {sorted(linked)}"


@needs_toolchain
def test_cycle_budget_from_the_disassembly(built):
    from firmware_protocol.boards.cycle_budget import PERIOD_US, analyse

    budget = analyse(built)
    work = budget.worst_per_sync()
    assert work.instructions > 0 and work.cycles_all_miss >= work.cycles_no_wait > 0
    # executed from cache (no flash wait) one period's work fits the 1 ms period on both links
    assert budget.us(work.cycles_no_wait) < PERIOD_US
    if built.link == "can":
        assert budget.us(work.cycles_all_miss) < PERIOD_US
    assert budget.irq_latency_cycles < NUCLEO_F446RE.sysclk_hz // 100_000  # < 10 us
    assert "per SYNC" in budget.render()


def test_missing_cross_compiler_is_one_line_naming_the_apt_install(monkeypatch, tmp_path, capsys):
    monkeypatch.setenv("PATH", str(tmp_path))
    with pytest.raises(ToolchainMissing) as exc:
        find_toolchain()
    assert INSTALL_HINT in str(exc.value) and "\n" not in str(exc.value)
    assert boards_main(["build", "nucleo-f446re", "--out", str(tmp_path / "out")]) == 1
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and INSTALL_HINT in err


def test_unknown_board_and_bad_node_are_usage_errors(capsys):
    assert boards_main(["build", "nucleo-f999zz"]) == 2
    assert boards_main(["build", "nucleo-f446re", "--node", "64"]) == 2
    assert board_named("nucleo_f446re") is NUCLEO_F446RE


def test_size_report_reads_arm_none_eabi_size_output():
    output = "   text\t   data\t    bss\t    dec\t    hex\tfilename\n   8096\t     12\t   5520\t  13628\t   353c\tx.elf\n"
    report = parse_berkeley(output, flash_bytes=512 * 1024, ram_bytes=128 * 1024)
    assert (report.flash_used, report.ram_used) == (8108, 5532)
    assert "1.55 %" in report.lines()[1]
    with pytest.raises(ValueError):
        parse_berkeley("not size output", 1, 1)
