"""Every ``from X import Y`` of our own packages names something that exists, the imports
inside functions included: pyflakes does not follow those, and a lazy import a file move
missed once broke the HIL bench with nothing but the realtime CI run to show it."""

from __future__ import annotations

import ast
import importlib
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
OURS = ("rtctl", "hil", "firmware_protocol", "plants", "tests")


def _from_imports():
    for package in OURS:
        for path in sorted((ROOT / package).rglob("*.py")):
            parts = path.relative_to(ROOT).with_suffix("").parts
            here = parts[:-1]  # the package a relative import starts from (for __init__.py too)
            for node in ast.walk(ast.parse(path.read_text())):
                if not isinstance(node, ast.ImportFrom):
                    continue
                if node.level:
                    base = list(here[: len(here) - node.level + 1])
                    module = ".".join(base + ([node.module] if node.module else []))
                else:
                    module = node.module or ""
                if module.split(".")[0] in OURS:
                    yield path.relative_to(ROOT), node.lineno, module, [a.name for a in node.names if a.name != "*"]


def _resolves(module: str, name: str) -> bool:
    if hasattr(importlib.import_module(module), name):
        return True
    try:
        importlib.import_module(f"{module}.{name}")  # a submodule
    except ImportError:
        return False
    return True


def test_every_from_import_of_our_packages_resolves():
    imports = list(_from_imports())
    assert len(imports) > 300  # the scan found the tree
    missing = [f"{path}:{line}: {module} has no {name}"
               for path, line, module, names in imports for name in names if not _resolves(module, name)]
    assert not missing, "\n".join(missing)


def test_the_scan_sees_an_import_inside_a_function(tmp_path, monkeypatch):
    (tmp_path / "rtctl").mkdir()
    (tmp_path / "rtctl" / "lazy.py").write_text("def f():\n    from rtctl.config import NoSuchName\n")
    monkeypatch.setattr(sys.modules[__name__], "ROOT", tmp_path)
    found = [(module, names) for _path, _line, module, names in _from_imports()]
    assert found == [("rtctl.config", ["NoSuchName"])]
    assert not _resolves("rtctl.config", "NoSuchName")
