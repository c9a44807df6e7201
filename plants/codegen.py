"""Turn sympy expressions into Numba source, and keep generated modules on disk.

Two jobs, both generic (no plant knowledge here):

- :func:`emit_assignments` prints a list of target = expression pairs as
  straight-line Python after common-subexpression elimination, using only
  ``math`` functions so that Numba compiles it in nopython mode;
- :func:`load_generated_module` writes a generated source file into the cache
  directory under a name derived from a key, and imports it. Numba's own
  ``cache=True`` then keeps the machine code beside it, so a second process
  imports the module and its compiled functions without sympy and without
  compiling.

The cache directory is ``$RTCTL_CACHE_DIR`` or ``~/.cache/rtctl``. A miss there looks in
:data:`SHIPPED_DIR` next: the generated modules the package ships (every plant's model
and its two kernels at the default parameters, written by ``rtctl build
--refresh-shipped``), so that an install without sympy runs the shipped controllers.
A shipped module is copied into the cache before it is imported: generated modules
import each other by name from there, and Numba writes its machine code beside them.
"""

from __future__ import annotations

import hashlib
import importlib
import importlib.util
import os
import sys
import tempfile
from pathlib import Path
from types import ModuleType
from typing import TYPE_CHECKING, Iterable, Mapping, Sequence

if TYPE_CHECKING:  # pragma: no cover
    import sympy

# Bump when the shape of generated code changes: it is part of every cache key.
CODEGEN_VERSION = "3"
SHIPPED_DIR = Path(__file__).parent / "generated"


def cache_dir() -> Path:
    """Where generated modules and Numba's cache files live (created on demand)."""
    root = os.environ.get("RTCTL_CACHE_DIR") or os.path.join(Path.home(), ".cache", "rtctl")
    path = Path(root)
    path.mkdir(parents=True, exist_ok=True)
    return path


def cache_key(*parts: object) -> str:
    """A short stable hash of the parts (their ``repr``)."""
    text = "\x1f".join(repr(p) for p in parts) + CODEGEN_VERSION
    return hashlib.sha256(text.encode()).hexdigest()[:20]


def emit_assignments(
    assignments: Sequence[tuple[str, "sympy.Expr"]],
    names: Mapping["sympy.Symbol", str],
    indent: str = "    ",
) -> list[str]:
    """Source lines computing each ``target = expr``, sharing subexpressions.

    ``names`` maps every free symbol of the expressions to the Python expression
    that reads it (for example ``{theta: "x[1]"}``); a symbol missing from it is
    an error, so that a forgotten parameter cannot become a silent global.
    """
    import sympy as sp
    from sympy.printing.pycode import PythonCodePrinter

    exprs = [sp.sympify(e) for _, e in assignments]
    free = set().union(*(e.free_symbols for e in exprs)) if exprs else set()
    missing = sorted(str(s) for s in free if s not in names)
    if missing:
        raise ValueError(f"no source given for symbols: {', '.join(missing)}")
    # Read every input once into a local: cheaper in Numba than repeated indexing,
    # and it keeps the printed expressions readable.
    local = {
        s: sp.Symbol(f"{s}_" if str(s).isidentifier() else f"_in{i}")
        for i, s in enumerate(sorted(free, key=str))
    }
    exprs = [e.xreplace(local) for e in exprs]
    temps = sp.numbered_symbols("_t")
    replacements, reduced = sp.cse(exprs, symbols=temps, optimizations="basic")
    printer = PythonCodePrinter({"fully_qualified_modules": True, "standard": "python3"})
    lines = [f"{indent}{local[s]} = {names[s]}" for s in sorted(free, key=str)]
    lines += [f"{indent}{sym} = {printer.doprint(expr)}" for sym, expr in replacements]
    lines += [f"{indent}{target} = {printer.doprint(expr)}" for (target, _), expr in zip(assignments, reduced)]
    return lines


def module_name(prefix: str, key: str) -> str:
    return f"{prefix}_{key}"


def generated_module_path(prefix: str, key: str) -> Path:
    return cache_dir() / f"{module_name(prefix, key)}.py"


def source_of(module: str) -> str | None:
    """Where the generated module named ``module`` would come from: "cache", "shipped"
    (:data:`SHIPPED_DIR`, copied into the cache on import) or None (to be generated)."""
    if (cache_dir() / f"{module}.py").exists():
        return "cache"
    return "shipped" if (SHIPPED_DIR / f"{module}.py").exists() else None


def import_cached_module(prefix: str, key: str) -> ModuleType | None:
    """The generated module for ``key`` if it is on disk, else ``None``."""
    path = generated_module_path(prefix, key)
    if not path.exists():
        shipped = SHIPPED_DIR / path.name
        if not shipped.exists():
            return None
        write_atomically(path, shipped.read_text())
    return _import(path)


def load_generated_module(prefix: str, key: str, source: str) -> ModuleType:
    """Write ``source`` (atomically) as the module for ``key`` unless present; import it."""
    path = generated_module_path(prefix, key)
    if not path.exists():
        write_atomically(path, source)
    return _import(path)


def write_atomically(path: Path, text: str) -> None:
    """Atomic rename: two processes writing the same module never see half a file."""
    fd, tmp = tempfile.mkstemp(dir=path.parent, suffix=".tmp")
    with os.fdopen(fd, "w") as fh:
        fh.write(text)
    os.replace(tmp, path)


def _import(path: Path) -> ModuleType:
    directory = str(path.parent)
    if directory not in sys.path:
        # Generated modules import each other by name (a kernel imports its plant).
        sys.path.insert(0, directory)
    name = path.stem
    if name in sys.modules:
        return sys.modules[name]
    return importlib.import_module(name)


def join_lines(blocks: Iterable[Iterable[str]]) -> str:
    return "\n".join(line for block in blocks for line in block) + "\n"
