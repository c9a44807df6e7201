"""A tune's result beside the controller file the project ships for the plant
(``rtctl/tuned/``): the certificate figures on which the shipped file is ahead, and the
commands its certificate records as having made it, so that a user whose default run
falls short knows which flags (and how long) the shipped one took."""

from __future__ import annotations

import math
import tomllib
from pathlib import Path
from typing import Any

from plants.base import Plant

from ..controller.gains import TUNED_DIR
from .certificate_text import comparison

# figures of a pair, not of one design: they have no meaning between two laws
_PAIR_ONLY = ("law / LQR",)


def shipped_file(plant: Plant, kind: str) -> Path | None:
    """The shipped controller file of ``kind`` ("lqr" or the law's) for the plant, if any."""
    path = TUNED_DIR / (f"{plant.name}-lqr.toml" if kind == "lqr" else f"{plant.name}.toml")
    return path if path.is_file() else None


def _ahead(mine: Any, theirs: Any, better: str) -> bool:
    """Whether ``theirs`` is strictly better than ``mine`` (None: never reached, the worst)."""
    if theirs is None or (isinstance(theirs, float) and math.isnan(theirs)):
        return False
    if mine is None or (isinstance(mine, float) and math.isnan(mine)):
        return True
    return theirs > mine if better == "higher" else theirs < mine


def beside_shipped(plant: Plant, kind: str, cert: dict[str, Any]) -> dict[str, Any] | None:
    """The figures of ``cert`` beside the shipped file's certificate, and how that file was
    made; None when the plant ships no file of this kind or its certificate lacks figures."""
    path = shipped_file(plant, kind)
    if path is None:
        return None
    shipped = tomllib.loads(path.read_text()).get("certificate", {})
    try:
        rows = comparison(cert, shipped)
    except (KeyError, StopIteration, TypeError):
        return None  # a certificate of another shape (no performance figures): nothing to set beside
    rows = [r for r in rows if not any(p in r["figure"] for p in _PAIR_ONLY)]
    ahead = [{"figure": r["figure"], "this_run": r["law"], "shipped": r["lqr"], "better": r["better"]}
             for r in rows if _ahead(r["law"], r["lqr"], r["better"])]
    search = shipped.get("search", {})
    return {"file": str(path.relative_to(TUNED_DIR.parent.parent)), "figures": len(rows), "shipped_ahead_on": ahead,
            "commands": list(search.get("commands", [])), "recertified": search.get("recertified")}


def format_beside_shipped(label: str, entry: dict[str, Any]) -> str:
    """What a person reads after the certificate: where the shipped file is ahead and what made it."""
    head = f"beside the shipped {entry['file']} ({label})"
    if not entry["shipped_ahead_on"]:
        return f"{head}: this run is as good on all {entry['figures']} figures"
    lines = [f"{head}: the shipped file is ahead on {len(entry['shipped_ahead_on'])} of {entry['figures']} figures",
             f"  {'figure':<72}{'this run':>11}{'shipped':>11}"]
    for r in entry["shipped_ahead_on"]:
        lines.append(f"  {r['figure'][:72]:<72}{_num(r['this_run']):>11}{_num(r['shipped']):>11}")
    if entry["commands"]:
        lines.append("  it was made by, in order (each run with the code of its day"
                     + (f"; recertified {entry['recertified']}" if entry["recertified"] else "") + "):")
        lines.extend(f"    {c}" for c in entry["commands"])
    else:
        lines.append("  its certificate does not record the commands that made it (docs/tuning.md may)")
    return "\n".join(lines)


def _num(v: Any) -> str:
    return "never" if v is None else f"{v:.4g}"
