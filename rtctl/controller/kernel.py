"""Load the compiled control kernel of a plant: from the disk cache, or derive it.

``load_kernel(plant)`` returns a :class:`Kernel` whose ``step(buf)`` is the
Numba function of :mod:`rtctl.controller.codegen`. The cache key is computed
without sympy (plant name, the source of its physics, the parameter values, the
gain structure and the generator's own source), so a process that finds the
kernel on disk never imports sympy: it imports the generated module and Numba
loads the machine code from its cache (about a second in all, measured by
``rtctl bench kernel``). On a miss the law is derived with sympy, printed and
compiled once.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from pathlib import Path
from types import ModuleType
from typing import Callable, Protocol

import numpy as np

from plants import codegen
from plants.base import Plant
from plants.numeric import compiled_plant, plant_module_key, plant_module_name

from .layout import KernelLayout

_PREFIX = "rtctl_kernel"
# Every file whose text decides a generated kernel's code. cycle_estimator is among them:
# the simulation loops call its compiled fold/predict_to, and Numba does not recompile a
# cached caller when a compiled callee in another file changes.
_GENERATOR_FILES = ("backstepping.py", "codegen.py", "lqr.py", "layout.py", "rollout_loops.py", "templates.py",
                    "stage_template.py", "chain_template.py", "lqr_template.py", "rollout_template.py", "kernel.py",
                    "cycle_estimator.py")
KINDS = ("backstepping", "lqr")


class ControllerGains(Protocol):
    """What a kernel needs of its gains: a shape check and a way into the buffer."""

    source: str

    def check(self, plant: Plant) -> "ControllerGains": ...

    def write_into(self, layout: KernelLayout, buf: np.ndarray) -> None: ...

    def as_dict(self) -> dict: ...


def _generator_fingerprint() -> str:
    here = Path(__file__).parent
    text = "".join((here / name).read_text() for name in _GENERATOR_FILES)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


@dataclass(frozen=True)
class Kernel:
    """A plant's compiled controller (``kind``: the law or the LQR peer), its buffer
    layout and the parameters baked into it."""

    plant: Plant
    module: ModuleType
    layout: KernelLayout
    params: np.ndarray
    kind: str = "backstepping"

    def __reduce__(self):
        """Sent to another process (a Dask worker) as what it is loaded from: the plant, its
        parameter values and the kind (the worker loads the compiled module from its cache)."""
        return _kernel_of, (self.plant, tuple(float(v) for v in self.params), self.kind)

    @property
    def step(self) -> Callable[[np.ndarray], int]:
        """The Numba dispatcher ``step(buf) -> status``."""
        return self.module.step

    def fast_step(self) -> Callable[[np.ndarray], int]:
        """``step`` without the dispatcher's type check: the compiled entry point for
        a 1-D C-contiguous float64 buffer (measured ~2x cheaper per call from Python)."""
        from numba import types

        from firmware_protocol.njit_frames import entry_point

        return entry_point(self.module.step, (types.Array(types.float64, 1, "C"),))

    def new_buffer(
        self,
        gains: ControllerGains,
        *,
        input_limit: tuple[float, ...] | None = None,
        psi_min_relative: float = 0.01,
        ref: tuple[float, ...] | None = None,
    ) -> np.ndarray:
        """A buffer with gains, limits and set point written in.

        ``psi_min`` is set to ``psi_min_relative`` x |det psi| at the equilibrium
        for these gains: the kernel then reports PSI_SINGULAR where psi has lost
        that fraction of its nominal size (an absolute bound would mean different
        things for every plant's units).
        """
        L = self.layout
        gains.check(self.plant)
        buf = L.new_buffer()
        gains.write_into(L, buf)
        if input_limit is not None:
            if len(input_limit) != L.m:
                raise ValueError(f"input limit needs {L.m} values, got {len(input_limit)}")
            buf[L.slice("tau_max")] = np.abs(np.asarray(input_limit, dtype=np.float64))
        if ref is not None:
            buf[L.slice("ref")] = np.asarray(ref, dtype=np.float64)
        probe = buf.copy()
        probe[L.slice("x")] = 0.0
        probe[L.slice("tau_max")] = np.inf
        self.step(probe)
        buf[L.offset("psi_min")] = psi_min_relative * abs(probe[L.offset("psi_det")])
        return buf

    def evaluate(self, buf: np.ndarray, x: np.ndarray, chi: np.ndarray | None = None) -> tuple[int, np.ndarray]:
        """Convenience (allocates): status and the buffer after one step at ``x``."""
        work = buf.copy()
        work[self.layout.slice("x")] = x
        if chi is not None:
            work[self.layout.slice("chi")] = chi
        status = self.step(work)
        return status, work


def kernel_key(plant: Plant, params: list[float], kind: str = "backstepping") -> str:
    return codegen.cache_key(
        "kernel", kind, plant.name, plant_module_key(plant), tuple(float(v) for v in params), "full-gains",
        _generator_fingerprint(),
    )


def generate_source(plant: Plant, values: list[float], kind: str) -> str:
    """Kernel source on a cache miss (the only place sympy is needed)."""
    if kind == "lqr":
        from .linear import linearise
        from .lqr import lqr_kernel_source

        return lqr_kernel_source(plant, linearise(plant, values).tau_eq)
    from .backstepping import derive_law
    from .codegen import kernel_source

    return kernel_source(plant, derive_law(plant), values)


def _kernel_of(plant: Plant, values: tuple[float, ...], kind: str) -> Kernel:
    """The kernel of ``plant`` with these parameter values (a pickled :class:`Kernel`)."""
    return load_kernel(plant, dict(zip(plant.params, values)), kind=kind)


def load_kernel(plant: Plant, params: dict[str, float] | None = None, kind: str = "backstepping",
                progress: Callable[[str], None] | None = None) -> Kernel:
    """The compiled kernel of ``kind`` for ``plant`` with parameter overrides ``params``.

    ``progress(what)`` is called before each step of a cache miss (deriving the plant's
    equations, deriving the law and generating its code, or taking the shipped source of
    either); a cached kernel never calls it, so a caller that was called knows that the
    Numba compile of the new module's functions is still to come, at their first call."""
    if kind not in KINDS:
        raise ValueError(f"controller kind must be one of {', '.join(KINDS)}, not {kind!r}")
    values = plant.param_vector(params)
    key = kernel_key(plant, values, kind)
    law = "LQR peer" if kind == "lqr" else "control law"
    if progress is not None:
        for what, module_name, derive in ((f"the {plant.name} equations of motion", plant_module_name(plant),
                                           "deriving {what} (sympy)"),
                                          (f"the {law}", codegen.module_name(_PREFIX, key),
                                           "deriving {what} and generating its code (sympy)")):
            source = codegen.source_of(module_name)
            if source is None:
                progress(derive.format(what=what))
            elif source == "shipped":
                progress(f"taking the shipped source of {what}")
    compiled_plant(plant)  # the kernel module imports the plant's compiled rhs by name
    module = codegen.import_cached_module(_PREFIX, key)
    if module is None:
        module = codegen.load_generated_module(_PREFIX, key, generate_source(plant, values, kind))
    layout = KernelLayout(n=plant.n, n1=plant.n1, n2=plant.n2, m=len(plant.input_names), lqr=kind == "lqr")
    return Kernel(plant=plant, module=module, layout=layout, params=np.array(values, dtype=np.float64), kind=kind)
