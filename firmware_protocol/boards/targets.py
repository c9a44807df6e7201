"""The boards the firmware is built for: sources, flags and the part's memory."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

BOARDS_DIR: Path = Path(__file__).resolve().parent
CORE_DIR: Path = BOARDS_DIR.parent / "c"

CORE_SOURCES: tuple[str, ...] = ("driver.c", "rig.c")
"""The portable core (its serial framing is in driver.c) and the generated pack/unpack, in c/."""

LINKS: tuple[str, ...] = ("serial", "can")


@dataclass(frozen=True)
class Board:
    name: str
    directory: Path
    common_sources: tuple[str, ...]
    link_sources: dict[str, str]          # link -> its source file
    linker_script: str
    cpu_flags: tuple[str, ...]
    flash_bytes: int
    ram_bytes: int
    flash_origin: int
    ram_origin: int
    sysclk_hz: int
    flash_wait_states: int

    def sources(self, link: str) -> list[Path]:
        """Board sources for one link, then the core's."""
        if link not in self.link_sources:
            raise ValueError(f"link must be one of {', '.join(self.link_sources)}, not {link!r}")
        board = [self.directory / s for s in (*self.common_sources, self.link_sources[link])]
        return board + [CORE_DIR / s for s in CORE_SOURCES]


NUCLEO_F446RE = Board(
    name="nucleo-f446re",
    directory=BOARDS_DIR / "nucleo_f446re",
    common_sources=("startup.c", "main.c", "clock.c", "timebase.c", "encoders.c",
                    "power_stage.c", "inputs.c", "iwdg.c"),
    link_sources={"serial": "link_serial.c", "can": "link_can.c"},
    linker_script="stm32f446re.ld",
    cpu_flags=("-mcpu=cortex-m4", "-mthumb", "-mfloat-abi=hard", "-mfpu=fpv4-sp-d16"),
    flash_bytes=512 * 1024,
    ram_bytes=128 * 1024,
    flash_origin=0x0800_0000,
    ram_origin=0x2000_0000,
    sysclk_hz=180_000_000,
    flash_wait_states=5,
)

BOARDS: dict[str, Board] = {NUCLEO_F446RE.name: NUCLEO_F446RE}


def board_named(name: str) -> Board:
    """A board by its name (nucleo-f446re; an underscore for the dash is accepted too)."""
    key = name.lower().replace("_", "-")
    if key not in BOARDS:
        raise ValueError(f"unknown board {name!r}: known are {', '.join(BOARDS)}")
    return BOARDS[key]
