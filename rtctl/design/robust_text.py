"""The worst case over a parameter box, for a person: a table of each controller's nominal
and worst figures side by side, where each worst lies, and a plot of every vector."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from plants.base import Plant


def _figures(plant: Plant) -> list[tuple[str, str, str]]:
    """(key, label, format) of the rows, in the plant's units."""
    q1 = plant.q_names[plant.unactuated_index[0]]
    q_unit = plant.state_units.get(q1, "")
    u_unit = plant.input_units[0] if plant.input_units else ""
    return [("region_share", "2-D region recovered", "%"),
            ("fell_share", "grid that fell (limits, diverged)", "%"),
            (f"largest_{q1}0", f"largest {q1}0 alone [{q_unit}]", ".3f"),
            ("settle_s", "settling from the book's condition [s]", ".2f"),
            ("rms_input_at_rest", f"RMS {plant.input_names[0]} at rest [{u_unit}]", ".4f"),
            ("slowest_pole", "slowest pole, linearised [1/s]", ".2f")]


def _value(v: Any, fmt: str, failed: int = 0, total: int = 0) -> str:
    if v is None:
        return f"never ({failed} of {total})" if failed else "-"
    return f"{100 * v:.1f}%" if fmt == "%" else format(v, fmt)


def format_robust(result: dict[str, Any], plant: Plant) -> str:
    vectors = result["vectors"]
    total = vectors["nominal"] + vectors["corners"] + vectors["samples"]
    all_corners = result.get("corners_in_box", vectors["corners"])
    corners = f"{vectors['corners']}" + (f" of the {all_corners}" if all_corners > vectors["corners"] else "")
    lines = [f"{plant.name}: the worst case over {total} parameter vectors (the nominal, {corners} "
             f"corners, {vectors['samples']} samples, seed {vectors['seed']}) in {result['seconds']:g} s",
             f"box: {result['box_text']}",
             f"scenario: {result['scenario']}; rest: {result['rest']}"]
    if result.get("grid"):
        lines.append(f"grid: {result['grid']}")
    labels = list(result["controllers"])
    head = f"{'figure':40s}" + "".join(f"{label + ' nominal':>16s}{label + ' worst':>18s}" for label in labels)
    lines += ["", head]
    for key, name, fmt in _figures(plant):
        row = f"{name:40s}"
        present = False
        for label in labels:
            entry = result["controllers"][label].get(key)
            if entry is None:
                row += f"{'-':>16s}{'-':>18s}"
                continue
            present = True
            nominal = "never" if entry["nominal"] is None and key == "settle_s" else _value(entry["nominal"], fmt)
            row += f"{nominal:>16s}{_value(entry['worst'], fmt, entry['failed'], total):>18s}"
        if present:
            lines.append(row)
    unstable = {label: result["controllers"][label]["slowest_pole"]["unstable_vectors"] for label in labels}
    lines.append("")
    lines.append("linearised loop unstable at: " + ", ".join(f"{label} {n} of {total}" for label, n in unstable.items()))
    share_key = "region_share" if "region_share" in result["controllers"][labels[0]] else \
        f"largest_{plant.q_names[plant.unactuated_index[0]]}0"
    for label in labels:
        at = result["controllers"][label][share_key]["worst_at"]
        lines.append(f"{label}'s worst {share_key.replace('_', ' ')} at: "
                     + ", ".join(f"{name} x{factor:.3g}" if plant.params[name] else f"{name} = {factor:.3g}"
                                 for name, factor in at.items()))
    return "\n".join(lines)


def plot_robust(result: dict[str, Any], plant: Plant, path: Path) -> None:
    """One panel per figure: each parameter vector a point, the first controller against
    the second (the diagonal: equal; the star: the nominal plant)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    labels = list(result["_runs"])
    if len(labels) < 2:
        raise ValueError("the plot compares two controllers")
    a, b = (result["_runs"][label] for label in labels[:2])
    q1 = plant.q_names[plant.unactuated_index[0]]
    q_unit = plant.state_units.get(q1, "")
    u_unit = plant.input_units[0] if plant.input_units else ""
    panels = [("share", "2-D region recovered [%]", 100.0, "higher is better"),
              ("largest", f"largest {q1}0 alone [{q_unit}]", 1.0, "higher is better"),
              ("settle_s", "settling from the book's condition [s]", 1.0, "lower is better; x: never"),
              ("rms_at_rest", f"RMS {plant.input_names[0]} at rest [{u_unit}]", 1.0, "lower is better")]
    panels = [p for p in panels if getattr(a, p[0])[0] is not None or p[0] == "settle_s"]
    is_corner = np.array([lab == "corner" for lab in result["_labels"]])
    fig, axes = plt.subplots(1, len(panels), figsize=(3.9 * len(panels), 3.9), squeeze=False)
    for ax, (attr, title, scale, hint) in zip(axes[0], panels):
        xs = getattr(b, attr)
        ys = getattr(a, attr)
        known = [v for v in xs + ys if v is not None]
        top = 1.15 * max(known) if known else 1.0
        x = np.array([top if v is None else v for v in xs], dtype=float) * scale
        y = np.array([top if v is None else v for v in ys], dtype=float) * scale
        never = np.array([u is None or v is None for u, v in zip(xs, ys)])
        lo, hi = min(x.min(), y.min()), max(x.max(), y.max())
        pad = 0.08 * (hi - lo) or 0.05 * abs(hi) or 1.0
        lo, hi = lo - pad, hi + pad
        ax.plot([lo, hi], [lo, hi], color="0.6", lw=0.8)
        for mask, marker, name in ((is_corner & ~never, "s", "corners"), (~is_corner & ~never, "o", "samples"),
                                   (never, "x", "never settled")):
            mask = mask.copy()
            mask[0] = False
            if mask.any():
                ax.scatter(x[mask], y[mask], marker=marker, s=22, alpha=0.75, label=name)
        ax.scatter([x[0]], [y[0]], marker="*", s=160, color="k", label="nominal", zorder=3)
        ax.set_xlim(lo, hi)
        ax.set_ylim(lo, hi)
        ax.set_xlabel(f"{labels[1]}", fontsize=9)
        ax.set_ylabel(f"{labels[0]}", fontsize=9)
        ax.set_title(f"{title}\n({hint})", fontsize=9)
    axes[0][0].legend(fontsize=7, loc="lower right")
    fig.suptitle(f"{plant.name}: {labels[0]} against {labels[1]} at each parameter vector of the box "
                 f"(digital scenario)", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def format_tuned_robust(cert: dict[str, Any], plant: Plant) -> str:
    """The worst case ``rtctl tune --robust`` certified, the law's beside its peer's."""
    from .robust import SUMMARY_KEYS

    sides = {"law" if cert.get("controller") != "lqr" else "LQR": cert["robust"]}
    if "peer" in cert and "robust" in cert["peer"]:
        sides["LQR"] = cert["peer"]["robust"]
    first = next(iter(sides.values()))
    result = {**{k: first[k] for k in SUMMARY_KEYS if k in first},
              "controllers": {label: {k: v for k, v in side.items() if k not in SUMMARY_KEYS}
                              for label, side in sides.items()}}
    return format_robust(result, plant)
