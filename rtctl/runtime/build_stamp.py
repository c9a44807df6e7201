"""Whether a rig config's loop is built: the stamp ``rtctl build`` writes, and the daemon's
check of it under systemd (a first start there never compiles)."""

from __future__ import annotations

import os
import platform
import sys
from pathlib import Path

import plants
from plants import codegen


class NotBuilt(Exception):
    """The config's loop is not built for this user; the text says how to build it."""


def under_systemd() -> bool:
    """systemd sets ``INVOCATION_ID`` for every unit it starts."""
    return bool(os.environ.get("INVOCATION_ID"))


def stamp_path(cfg) -> Path:
    """Where the stamp of ``cfg``'s build lives: keyed by the compiled decision (whose
    name holds the kernel's and the sources' keys), Numba, Python and the CPU. Imports the
    generated modules without compiling them (Numba compiles at the first call)."""
    import numba

    from ..controller.gains import load_controller
    from ..controller.kernel import load_kernel
    from .cycle_decision import load_decision_module

    plant = plants.get(cfg.rig.plant)
    kind, _ = load_controller(cfg.controller.gains, plant)
    decision = load_decision_module(load_kernel(plant, kind=kind)).__name__
    key = codegen.cache_key("built", decision, numba.__version__, sys.version, platform.machine())
    return codegen.cache_dir() / f"built-{key}.json"


def require_built(cfg, config_path: str | Path) -> None:
    """Under systemd: NotBuilt unless ``rtctl build`` has built ``cfg`` for this user."""
    if not under_systemd() or stamp_path(cfg).exists():
        return
    raise NotBuilt(f"{config_path} is not built for this user (cache {codegen.cache_dir()}): run "
                   f"`rtctl build --config {config_path}` as the daemon's user, with the unit's "
                   f"RTCTL_CACHE_DIR, before starting it under systemd (the first start would "
                   f"otherwise compile for tens of seconds)")
