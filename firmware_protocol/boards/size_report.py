"""Flash and RAM use of a linked firmware, from arm-none-eabi-size, against the part's.

Flash holds text (code, constants, the vector table) and data's initial
values; RAM holds data and bss, and bss includes the linker script's 4 KiB
stack reservation.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from firmware_protocol.boards.targets import Board
from firmware_protocol.boards.toolchain import Toolchain


@dataclass(frozen=True)
class SizeReport:
    text: int
    data: int
    bss: int
    flash_bytes: int                      # the part's
    ram_bytes: int

    @property
    def flash_used(self) -> int:
        return self.text + self.data

    @property
    def ram_used(self) -> int:
        return self.data + self.bss

    def lines(self) -> list[str]:
        """The report as printed by the build."""
        return [
            f"text {self.text} B, data {self.data} B, bss {self.bss} B (incl. the 4 KiB stack)",
            f"flash {self.flash_used} B of {self.flash_bytes // 1024} KiB "
            f"({100.0 * self.flash_used / self.flash_bytes:.2f} %)",
            f"RAM   {self.ram_used} B of {self.ram_bytes // 1024} KiB "
            f"({100.0 * self.ram_used / self.ram_bytes:.2f} %)",
        ]


def parse_berkeley(output: str, flash_bytes: int, ram_bytes: int) -> SizeReport:
    """arm-none-eabi-size's default (Berkeley) output for one file: header, then text data bss ..."""
    rows = [line.split() for line in output.strip().splitlines()]
    if len(rows) < 2 or rows[0][:3] != ["text", "data", "bss"]:
        raise ValueError(f"not the output of arm-none-eabi-size: {output!r}")
    text, data, bss = (int(v) for v in rows[1][:3])
    return SizeReport(text=text, data=data, bss=bss, flash_bytes=flash_bytes, ram_bytes=ram_bytes)


def measure(tools: Toolchain, board: Board, elf: Path) -> SizeReport:
    return parse_berkeley(tools.run(tools.size, str(elf)), board.flash_bytes, board.ram_bytes)
