"""The GNU Arm Embedded toolchain (Debian's gcc-arm-none-eabi), found on PATH."""

from __future__ import annotations

import shutil
import subprocess
from dataclasses import dataclass
from pathlib import Path

INSTALL_HINT = "apt install gcc-arm-none-eabi libnewlib-arm-none-eabi"
PREFIX = "arm-none-eabi-"


class ToolchainMissing(RuntimeError):
    """arm-none-eabi-gcc (or one of its binutils) is not on PATH; the message is one line."""


@dataclass(frozen=True)
class Toolchain:
    gcc: Path
    objcopy: Path
    size: Path
    objdump: Path
    nm: Path

    def run(self, tool: Path, *args: str) -> str:
        """Run one tool; its stdout, or RuntimeError with its stderr."""
        result = subprocess.run([str(tool), *args], capture_output=True, text=True)
        if result.returncode != 0:
            raise RuntimeError(f"{tool.name} {' '.join(args)} failed:\n{result.stderr.strip()}")
        return result.stdout


def find_toolchain() -> Toolchain:
    """The cross toolchain's tools, or ToolchainMissing naming the apt line that installs them."""
    paths: dict[str, Path] = {}
    for tool in ("gcc", "objcopy", "size", "objdump", "nm"):
        found = shutil.which(PREFIX + tool)
        if found is None:
            raise ToolchainMissing(f"{PREFIX}{tool} not found: {INSTALL_HINT}")
        paths[tool] = Path(found)
    return Toolchain(**paths)
