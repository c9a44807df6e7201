"""``rtctl build``: compile what a rig config needs before the daemon first starts.

Two jobs:

- **build a rig config** (the rig PC, after ``pip install rtctl``): the loop is built as
  the daemon builds it (plant, kernel, estimator, compiled decision; no wire traffic),
  so Numba writes its machine code into the cache of the user who runs it; a stamp
  there says the config is built. Under systemd the daemon refuses a config that is
  not built (:mod:`rtctl.runtime.build_stamp`) rather than compile at its first start.
- **refresh the shipped sources** (a developer, with ``rtctl[design]``): every plant's
  model and both its kernels at the default parameters derived with sympy and written
  to :data:`plants.codegen.SHIPPED_DIR`, which an install without sympy reads.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterable

import plants
from plants import codegen

from .runtime.build_stamp import stamp_path

EXAMPLES_DIR = Path(__file__).parent / "examples"
KERNEL_KINDS = ("backstepping", "lqr")


class BuildError(Exception):
    """A build that cannot be done, in words a user can act on."""


@dataclass(frozen=True)
class Built:
    """One rig config built: what, how long, and the stamp that says so."""

    config: Path
    plant: str
    controller: str
    seconds: float
    stamp: Path


def build_config(path: str | Path, say: Callable[[str], None] = lambda text: None) -> Built:
    """Build the loop of the rig config at ``path`` and stamp it built."""
    from .config import load_config
    from .jsonout import strict_dumps
    from .runtime.loop import ControlLoop

    cfg = load_config(path)
    t0 = time.monotonic()
    say(f"{path}: building the {cfg.rig.plant} loop (kernel, estimator, compiled decision)")
    loop = ControlLoop(cfg, link=None)
    seconds = time.monotonic() - t0
    stamp = stamp_path(cfg)
    stamp.write_text(strict_dumps({"config": str(Path(path).resolve()), "plant": cfg.rig.plant,
                                   "controller": loop.controller_kind, "seconds": round(seconds, 2),
                                   "built_unix_s": round(time.time())}) + "\n")
    return Built(Path(path), cfg.rig.plant, loop.controller_kind, seconds, stamp)


def shipped_configs() -> list[Path]:
    """The rig configs the package ships (``rtctl/examples``)."""
    return sorted(EXAMPLES_DIR.glob("rig-*.toml"))


def _need_sympy() -> None:
    try:
        import sympy  # noqa: F401
    except ImportError:
        raise BuildError("refreshing the shipped sources derives them with sympy: "
                         "pip install 'rtctl[design]'") from None


def shipped_sources(plant) -> dict[str, Callable[[], str]]:
    """The modules shipped for ``plant`` (its model, then its kernels at the default
    parameters) by name, each with the call that derives its source (sympy)."""
    from plants.numeric import _PREFIX as PLANT_PREFIX
    from plants.numeric import plant_module_key, plant_source

    from .controller.kernel import _PREFIX as KERNEL_PREFIX
    from .controller.kernel import generate_source, kernel_key

    values = plant.param_vector()
    sources = {codegen.module_name(PLANT_PREFIX, plant_module_key(plant)): lambda: plant_source(plant)}
    for kind in KERNEL_KINDS:
        sources[codegen.module_name(KERNEL_PREFIX, kernel_key(plant, values, kind))] = (
            lambda k=kind: generate_source(plant, values, k))
    return sources


def refresh_shipped(names: Iterable[str] = plants.NAMES, say: Callable[[str], None] = lambda text: None,
                    target: Path | None = None) -> list[Path]:
    """Derive every plant's model and kernels at the default parameters into ``target``
    (default :data:`plants.codegen.SHIPPED_DIR`); when every plant is refreshed, files there
    of older keys are removed."""
    _need_sympy()
    names = tuple(names)
    target = codegen.SHIPPED_DIR if target is None else target
    target.mkdir(parents=True, exist_ok=True)
    written: list[Path] = []
    for name in names:
        t0 = time.monotonic()
        for module, source in shipped_sources(plants.get(name)).items():
            path = target / f"{module}.py"
            codegen.write_atomically(path, source())
            written.append(path)
        say(f"{name}: model and {len(KERNEL_KINDS)} kernels derived in {time.monotonic() - t0:.1f} s")
    if set(names) == set(plants.NAMES):
        for stale in set(target.glob("*.py")) - set(written):
            stale.unlink()
    return written


def missing_shipped(names: Iterable[str] = plants.NAMES) -> list[str]:
    """The shipped modules the current sources' keys name and :data:`SHIPPED_DIR` lacks."""
    return [f"{name}: {module}" for name in names for module in shipped_sources(plants.get(name))
            if not (codegen.SHIPPED_DIR / f"{module}.py").exists()]
