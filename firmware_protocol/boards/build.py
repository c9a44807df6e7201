"""Cross-compile one board's firmware: objects, the linked .elf, .bin, .hex and a map.

Board files are compiled with -Werror; the core's with the same warnings
shown but not fatal (they are another module's, checked by its own tests).
The output goes outside the repository: ``$RTCTL_CACHE_DIR/firmware/<board>-<link>-node<N>``
(default ``~/.cache/rtctl``) unless ``out_dir`` says where.
"""

from __future__ import annotations

import os
import subprocess
from dataclasses import dataclass
from pathlib import Path

from firmware_protocol.boards.size_report import SizeReport, measure
from firmware_protocol.boards.targets import CORE_DIR, Board
from firmware_protocol.boards.toolchain import Toolchain, find_toolchain

COMMON_FLAGS: tuple[str, ...] = (
    "-std=c99", "-O2", "-g", "-ffunction-sections", "-fdata-sections",
    "-fno-jump-tables",                   # every branch target visible to the cycle budget
    "-Wall", "-Wextra",
)
LINK_FLAGS: tuple[str, ...] = ("-Wl,--gc-sections", "-nostartfiles", "--specs=nano.specs")


@dataclass(frozen=True)
class BuildResult:
    board: Board
    link: str
    node_id: int
    elf: Path
    bin: Path
    hex: Path
    map: Path
    size: SizeReport
    warnings: str                         # the compiler's stderr, if any


def default_out_dir(board: Board, link: str, node_id: int) -> Path:
    root = os.environ.get("RTCTL_CACHE_DIR") or str(Path.home() / ".cache" / "rtctl")
    return Path(root) / "firmware" / f"{board.name}-{link}-node{node_id}"


def compile_flags(board: Board, link: str, node_id: int) -> list[str]:
    """Everything the compiler is given but the file: CPU, optimisation, defines, includes."""
    return [*board.cpu_flags, *COMMON_FLAGS,
            f"-DBOARD_LINK_{link.upper()}=1", f"-DBOARD_NODE_ID={node_id}u",
            "-I", str(board.directory), "-I", str(CORE_DIR)]


def build(board: Board, link: str = "serial", node_id: int = 0, out_dir: Path | None = None,
          toolchain: Toolchain | None = None) -> BuildResult:
    """Build board/link/node into out_dir; RuntimeError with the compiler's output if it fails."""
    if not 0 <= node_id <= 63:
        raise ValueError(f"node id must be 0..63, not {node_id}")
    tools = toolchain or find_toolchain()
    sources = board.sources(link)
    out = Path(out_dir) if out_dir is not None else default_out_dir(board, link, node_id)
    (out / "obj").mkdir(parents=True, exist_ok=True)
    flags = compile_flags(board, link, node_id)
    warnings: list[str] = []
    objects: list[Path] = []
    for source in sources:
        obj = out / "obj" / (source.stem + ".o")
        fatal = ["-Werror"] if source.parent == board.directory else []
        result = _run_gcc(tools, [*flags, *fatal, "-c", str(source), "-o", str(obj)])
        warnings.append(result)
        objects.append(obj)
    stem = out / f"rtctl-driver-{board.name}-{link}"
    elf, map_file = stem.with_suffix(".elf"), stem.with_suffix(".map")
    warnings.append(_run_gcc(tools, [*board.cpu_flags, *LINK_FLAGS,
                                     "-T", str(board.directory / board.linker_script),
                                     f"-Wl,-Map={map_file}", *map(str, objects), "-o", str(elf)]))
    bin_file, hex_file = stem.with_suffix(".bin"), stem.with_suffix(".hex")
    tools.run(tools.objcopy, "-O", "binary", str(elf), str(bin_file))
    tools.run(tools.objcopy, "-O", "ihex", str(elf), str(hex_file))
    return BuildResult(board=board, link=link, node_id=node_id, elf=elf, bin=bin_file,
                       hex=hex_file, map=map_file, size=measure(tools, board, elf),
                       warnings="".join(w for w in warnings if w))


def _run_gcc(tools: Toolchain, args: list[str]) -> str:
    result = subprocess.run([str(tools.gcc), *args], capture_output=True, text=True)
    if result.returncode != 0:
        raise RuntimeError(f"arm-none-eabi-gcc failed:\n{result.stderr.strip()}")
    return result.stderr
