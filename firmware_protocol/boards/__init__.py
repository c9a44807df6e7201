"""Driver firmware for real boards: the portable core (firmware_protocol/c) with a board's HAL.

``python -m firmware_protocol.boards build nucleo-f446re`` cross-compiles it with
arm-none-eabi-gcc and prints the size report; ``... budget nucleo-f446re`` the
cycle budget counted from the disassembly. docs/firmware-board.md is the guide.
"""

from firmware_protocol.boards.targets import BOARDS, LINKS, Board, board_named
from firmware_protocol.boards.toolchain import INSTALL_HINT, ToolchainMissing, find_toolchain

__all__ = ["BOARDS", "LINKS", "Board", "board_named", "INSTALL_HINT", "ToolchainMissing", "find_toolchain"]
