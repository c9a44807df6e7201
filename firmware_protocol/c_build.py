"""Build the C driver firmware for this host with the system C compiler, cached.

``build_library()`` compiles the core (``c/driver.c``), the generated pack/unpack
(``c/rig.c``) and the host's HAL (``c/host/host_hal.c``) into one shared library
that ``hil/c_firmware.py`` loads with ctypes; ``build_executable()`` builds a host
program from the same sources (the sanitizer harness). Both are cached under
``$RTCTL_CACHE_DIR`` (default ``~/.cache/rtctl``) by the hash of every source and
header, the flags and the compiler, so an edited source is never served stale;
each is compiled to a temporary name and renamed into place, so two processes
building at once never see half a file.
"""

from __future__ import annotations

import hashlib
import os
import shutil
import subprocess
from pathlib import Path

C_DIR: Path = Path(__file__).with_name("c")
HOST_DIR: Path = C_DIR / "host"

CORE_SOURCES: tuple[str, ...] = ("driver.c", "rig.c", "host/host_hal.c")
"""The sources of the host library, relative to ``c/``."""

HEADERS: tuple[str, ...] = ("driver.h", "driver_hal.h", "driver_rules.h", "rig.h", "host/host_hal.h")

LIBRARY_FLAGS: tuple[str, ...] = ("-std=c99", "-O2", "-Wall", "-Wextra", "-Werror", "-fPIC", "-shared")

SANITIZER_FLAGS: tuple[str, ...] = ("-std=c99", "-O1", "-g", "-Wall", "-Wextra", "-Werror",
                                    "-fsanitize=address,undefined", "-fno-sanitize-recover=all",
                                    "-fno-omit-frame-pointer")

NO_COMPILER = 'the C driver needs a C compiler (cc): apt install gcc, or use driver = "python"'


class CBuildError(RuntimeError):
    """The C firmware could not be built; the message says why in one line (or the compiler's output)."""


def compiler() -> str:
    """The system C compiler's path; CBuildError with the install hint if there is none."""
    cc = shutil.which("cc")
    if cc is None:
        raise CBuildError(NO_COMPILER)
    return os.path.realpath(cc)


def cache_dir() -> Path:
    """Where built firmware is kept: ``$RTCTL_CACHE_DIR`` or ``~/.cache/rtctl``."""
    root = os.environ.get("RTCTL_CACHE_DIR") or str(Path.home() / ".cache" / "rtctl")
    return Path(root)


def _key(sources: tuple[Path, ...], flags: tuple[str, ...], cc: str) -> str:
    digest = hashlib.sha256()
    for path in (*sources, *(C_DIR / h for h in HEADERS)):
        digest.update(str(path.relative_to(C_DIR) if path.is_relative_to(C_DIR) else path).encode())
        digest.update(path.read_bytes())
    digest.update("\0".join((*flags, cc)).encode())
    return digest.hexdigest()[:16]


def _build(sources: tuple[Path, ...], flags: tuple[str, ...], stem: str, suffix: str) -> Path:
    cc = compiler()
    out_dir = cache_dir()
    target = out_dir / f"{stem}_{_key(sources, flags, cc)}{suffix}"
    if target.exists():
        return target
    out_dir.mkdir(parents=True, exist_ok=True)
    tmp = target.with_name(f".{target.name}.{os.getpid()}.tmp")
    cmd = [cc, *flags, "-I", str(C_DIR), "-I", str(HOST_DIR), *map(str, sources), "-o", str(tmp), "-lm"]
    try:
        result = subprocess.run(cmd, capture_output=True, text=True)
        if result.returncode != 0:
            raise CBuildError(f"building {target.name} failed:\n{result.stderr.strip()}")
        os.replace(tmp, target)  # atomic: a reader sees no file or the whole one
    finally:
        tmp.unlink(missing_ok=True)
    return target


def build_library() -> Path:
    """The host shared library of the driver core (built at first use, then cached)."""
    return _build(tuple(C_DIR / s for s in CORE_SOURCES), LIBRARY_FLAGS, "rtctl_c_driver", ".so")


def build_executable(main_source: Path, flags: tuple[str, ...] = SANITIZER_FLAGS, stem: str = "rtctl_c_driver_fuzz") -> Path:
    """A host program: ``main_source`` linked with the core's sources (cached likewise)."""
    return _build((*(C_DIR / s for s in CORE_SOURCES), Path(main_source)), flags, stem, "")
