"""The rig configuration read cheaply: ``tomllib`` alone, unvalidated, for the clients
that need one or two keys (``rtctl ctl``: the socket; ``rtctl scope``: the run and the
loop's CPUs). :mod:`rtctl.config` validates every key, but imports pydantic, the codecs
and python-can: many times what these clients cost otherwise. Paths resolve as
:func:`rtctl.config.load_config` resolves them (``~`` expanded, relative to the file).
"""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Any


class RigTomlError(ValueError):
    """The rig configuration cannot give what is asked: one line naming the file."""


def read_rig_toml(path: str | Path) -> dict[str, Any]:
    """The rig TOML as a mapping; RigTomlError naming the file when it cannot be read."""
    p = Path(path)
    if p.is_dir():
        raise RigTomlError(f"config {str(p)!r} is a directory: give the rig's .toml file")
    try:
        return tomllib.loads(p.read_bytes().decode("utf-8"))
    except FileNotFoundError:
        raise RigTomlError(f"config file {str(p)!r} not found") from None
    except UnicodeDecodeError as exc:
        raise RigTomlError(f"{p}: not UTF-8 text (byte {exc.start}): a TOML file must be UTF-8") from None
    except OSError as exc:
        raise RigTomlError(f"{p}: cannot read: {exc.strerror}") from None
    except tomllib.TOMLDecodeError as exc:
        raise RigTomlError(f"{p}: not valid TOML: {exc}") from None


def rig_table(doc: dict[str, Any], name: str, path: str | Path) -> dict[str, Any]:
    """Section ``[name]`` of the document (empty when absent)."""
    table = doc.get(name, {})
    if not isinstance(table, dict):
        raise RigTomlError(f"{path}: [{name}] must be a table, not {type(table).__name__}")
    return table


def resolve_rig_path(text: str, path: str | Path) -> Path:
    """A path from the rig TOML: ``~`` expanded, a relative one against the file's directory."""
    target = Path(text).expanduser()
    return target if target.is_absolute() else (Path(path).parent / target).resolve()
