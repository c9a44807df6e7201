"""python -m firmware_protocol.boards {build,budget,list}: build a board's firmware, print its figures.

Exit status: 0 built; 1 the toolchain is missing or the build failed (one line
on stderr, or the compiler's output); 2 a usage error.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from firmware_protocol.boards.targets import BOARDS, LINKS, board_named
from firmware_protocol.boards.toolchain import ToolchainMissing


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m firmware_protocol.boards",
                                     description="Build the rtctl driver firmware for a board.")
    sub = parser.add_subparsers(dest="command", required=True)
    for name, help_text in (("build", "cross-compile: .elf, .bin, .hex and the size report"),
                            ("budget", "build, then the worst-case cycle budget from the disassembly")):
        cmd = sub.add_parser(name, help=help_text)
        cmd.add_argument("board", help=f"one of: {', '.join(BOARDS)}")
        cmd.add_argument("--link", choices=LINKS, default="serial",
                         help="serial (USART2 on the ST-LINK's virtual COM port, default) or can (bxCAN)")
        cmd.add_argument("--node", type=int, default=0, help="node id 0..63 (default 0)")
        cmd.add_argument("--out", type=Path, default=None,
                         help="build directory (default $RTCTL_CACHE_DIR/firmware/..., outside the repository)")
    sub.add_parser("list", help="the boards")
    return parser


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    if args.command == "list":
        for board in BOARDS.values():
            print(f"{board.name}: {board.flash_bytes // 1024} KiB flash, {board.ram_bytes // 1024} KiB RAM, "
                  f"{board.sysclk_hz // 1_000_000} MHz")
        return 0
    try:
        board = board_named(args.board)
        if not 0 <= args.node <= 63:
            raise ValueError(f"--node must be 0..63, not {args.node}")
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    from firmware_protocol.boards.build import build

    try:
        result = build(board, link=args.link, node_id=args.node, out_dir=args.out)
    except ToolchainMissing as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    except RuntimeError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    if result.warnings:
        print(result.warnings, file=sys.stderr, end="")
    print(f"{board.name} ({args.link}, node {args.node}): {result.elf}")
    print(f"  also {result.bin.name}, {result.hex.name}, {result.map.name}")
    for line in result.size.lines():
        print(f"  {line}")
    if args.command == "budget":
        from firmware_protocol.boards.cycle_budget import analyse

        print()
        print(analyse(result).render())
    return 0


if __name__ == "__main__":
    sys.exit(main())
