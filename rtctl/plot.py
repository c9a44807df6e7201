"""``rtctl plot RUN``: a run of the lab daemon drawn for the person at the rig.

RUN is a run directory (or its ``latest`` link), one segment, or a ``.npz``. The
sidecar (``telemetry_files.load_meta``) names the plant and controller in the title
and gives the events and the faults. Panels: each estimated position in its unit (the
reference under x; the rail and the soft limit dashed), the force (the clamp dashed),
and the timing (wake-up lateness, SYNC -> COMMAND; on a second axis the running counts
of cycles without a SENSOR and of overruns). Behind every panel the loop's modes are
coloured bands; each arming is drawn after the last on one cycling-time axis with a
hatched gap for the time the loop idled (:mod:`rtctl.plot_layout`); a FAULT is a red
line with its reason, each event a grey line with its text. Long runs are decimated,
min/max per bin, a segment at a time (:mod:`rtctl.plot_decimate`).
"""

from __future__ import annotations

import math
import textwrap
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from .plot_decimate import Trace, decimate
from .plot_layout import Layout, scan
from .runtime.modes import Mode
from .runtime.telemetry_files import load_meta, segment_stems

MODE_COLOURS = {Mode.IDLE: "0.75", Mode.ARMED: "tab:cyan", Mode.CATCHING: "gold", Mode.RUNNING: "tab:green",
                Mode.STOPPED: "tab:purple", Mode.FAULT: "tab:red", Mode.CHECKING: "tab:brown",
                Mode.SWINGING: "tab:orange"}
MODE_ALPHA = 0.13
CLAMP_COLOUR = "tab:brown"
RAIL_COLOUR = "0.25"
SOFT_COLOUR = "tab:orange"
# sidecar meta keys the daemon may carry (docs/telemetry.md); the plant's own values otherwise
META_INPUT_LIMIT = "input_limit"
META_TRAVEL_SOFT_LIMIT = "travel_soft_limit"
META_ANGLE_WINDOW = "angle_window_rad"


def plot_log(path: str, out: str) -> str:
    """Write the figure of the run, segment or log at ``path`` to ``out``; FileNotFoundError
    where there is no telemetry, ValueError for a log it cannot plot."""
    import matplotlib.pyplot as plt

    fig = log_figure(path)
    try:
        fig.savefig(out, dpi=100)
    finally:
        plt.close(fig)
    return out


def _plant(meta: Mapping[str, Any]):
    try:
        import plants

        return plants.get(str(meta.get("plant")))
    except (KeyError, ImportError):
        return None


def _unit(name: str, meta: Mapping[str, Any], plant) -> str:
    units = meta.get("units") if isinstance(meta.get("units"), dict) else {}
    if f"est_{name}" in units:
        return str(units[f"est_{name}"])
    if plant is not None and name in plant.state_units:
        return str(plant.state_units[name])
    return "m" if name in ("x", "y", "z") else "rad"


def _number(meta: Mapping[str, Any], key: str) -> float | None:
    value = meta.get(key)
    return float(value) if isinstance(value, (int, float)) and math.isfinite(value) and value > 0 else None


def _keep_the_clamp_readable(ax, raw, clamp: float, unit: str) -> None:
    """A law's force before the clamp far beyond it (a catch with a large rate estimate) would
    squash the commanded force to a line: the axis stays at twice the clamp, and the peak is
    said in words."""
    if raw is None or not len(raw.y) or not np.isfinite(raw.y).any():
        return
    peak = float(np.nanmax(np.abs(raw.y)))
    if peak > 3.0 * clamp:
        ax.set_ylim(-2.0 * clamp, 2.0 * clamp)
        ax.annotate(f"the law's force before the clamp reaches {peak:.0f} {unit} (off the axis)", (0.99, 0.96),
                    xycoords="axes fraction", ha="right", va="top", fontsize=7, color="0.35",
                    gid="note:raw-off-axis")


def force_limit(meta: Mapping[str, Any]) -> tuple[float, str] | None:
    """The clamp and where it comes from: the sidecar's ``input_limit`` (the config's),
    else the plant's input limit; None when neither is known."""
    limit = _number(meta, META_INPUT_LIMIT)
    if limit is not None:
        return limit, "clamp"
    plant = _plant(meta)
    if plant is not None and plant.input_limit:
        return float(plant.input_limit[0]), "the plant's input limit"
    return None


def _hline_pair(ax, value: float, colour: str, label: str) -> None:
    for sign in (1, -1):
        ax.axhline(sign * value, color=colour, lw=0.9, ls="--", zorder=1, label=label if sign > 0 else None,
                   gid=f"limit:{label}")


def _draw(ax, trace: Trace | None, **kw) -> None:
    if trace is not None:
        ax.plot(trace.x, trace.y, **kw)


def log_figure(path: str):
    """The matplotlib figure of the run at ``path`` (the caller closes it)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Patch
    from matplotlib.ticker import FuncFormatter

    stems = segment_stems(path)
    if not stems:
        raise FileNotFoundError(f"no telemetry at {str(path)!r} (expected a run directory, a .npz, "
                                f"or a .f64 with its .json)")
    meta = load_meta(path)
    layout = scan(stems, meta)
    columns = list(meta.get("columns") or [])
    positions = [c[4:] for c in columns if c.startswith("est_") and not c.endswith("_dot")]
    if not columns:  # a bare .npz: its own members
        from .runtime.telemetry_files import load

        columns = list(load(stems[-1], last_rows=1))
        positions = [c[4:] for c in columns if c.startswith("est_") and not c.endswith("_dot")]
    wanted = [f"est_{p}" for p in positions] + ["ref", "force_cmd", "force_raw", "lateness_us",
                                                 "sync_to_command_us", "missing_sensors", "overruns"]
    traces = decimate(stems, layout, wanted)
    if "force_cmd" not in traces:
        raise ValueError(f"{path}: not a telemetry log of rtctl daemon: no column 'force_cmd'")
    plant = _plant(meta)

    panels = len(positions) + 2
    fig, axes = plt.subplots(panels, 1, figsize=(10, 2.2 * panels + 0.9), sharex=True, squeeze=False)
    axes = list(axes[:, 0])
    actuated = plant.actuated[0] if plant is not None else "x"
    for ax, name in zip(axes, positions):
        unit = _unit(name, meta, plant)
        if name == actuated:
            _draw(ax, traces.get("ref"), lw=1.6, color="0.6", zorder=2, label=f"reference [{unit}]")
        _draw(ax, traces.get(f"est_{name}"), lw=0.8, color="tab:blue", zorder=3, label=f"{name} (estimate) [{unit}]")
        if plant is not None and name in plant.state_limits:
            _hline_pair(ax, float(plant.state_limits[name]), RAIL_COLOUR, f"rail +-{plant.state_limits[name]:g} {unit}")
        soft = _number(meta, META_TRAVEL_SOFT_LIMIT) if name == actuated else _number(meta, META_ANGLE_WINDOW)
        if soft is not None:
            what = "soft limit" if name == actuated else "angle window (while balancing)"
            _hline_pair(ax, soft, SOFT_COLOUR, f"{what} +-{soft:g} {unit}")
        ax.set_ylabel(f"{name} [{unit}]")
    force = axes[-2]
    # the plant's input (the cart's force F in N, the Furuta arm's torque tau in N m)
    input_name, input_unit = (plant.input_names[0], plant.input_units[0]) if plant is not None else ("F", "N")
    what = "force" if input_unit == "N" else "input"
    _draw(force, traces.get("force_raw"), lw=0.5, color="0.6", zorder=2, label=f"law's {what} before the clamp")
    _draw(force, traces["force_cmd"], lw=0.7, color="tab:orange", zorder=3, label=f"commanded {what} {input_name}")
    clamp = force_limit(meta)
    if clamp is not None:
        _hline_pair(force, clamp[0], CLAMP_COLOUR, f"{clamp[1]} +-{clamp[0]:g} {input_unit}")
        _keep_the_clamp_readable(force, traces.get("force_raw"), clamp[0], input_unit)
    force.set_ylabel(f"{input_name} [{input_unit}]")
    _timing_panel(axes[-1], traces)

    for span in layout.modes:
        for ax in axes:
            ax.axvspan(span.start, span.end, color=MODE_COLOURS[span.mode], alpha=MODE_ALPHA * (1.6 if span.idle else 1),
                       lw=0, zorder=0, hatch="//" if span.idle else None, gid=f"mode:{span.mode.name}")
    for start, end, label in layout.gaps:
        axes[-1].annotate(label.replace("not cycling", "idle"), ((start + end) / 2, 0.5), xycoords=("data", "axes fraction"), rotation=90,
                          ha="center", va="center", fontsize=7, color="0.3")
    for x, texts in _grouped(layout.events):
        for ax in axes:
            ax.axvline(x, color="0.45", lw=0.6, ls=":", zorder=1)
        axes[0].annotate("\n".join(textwrap.shorten(t, 34, placeholder="...") for t in texts), (x, 1.0),
                         xycoords=("data", "axes fraction"), xytext=(2, -3), textcoords="offset points",
                         fontsize=6.5, color="0.3", va="top", ha="left", rotation=90, annotation_clip=True)
    for n, mark in enumerate(layout.faults):
        for ax in axes:
            ax.axvline(mark.x, color="tab:red", lw=1.3, zorder=4)
        t = layout.cycling_time(mark.x)
        when = f"cycle {mark.cycle}" + (f", {t:.3f} s" if t is not None else "")
        label = f"FAULT ({when}): {mark.text}" if mark.text else f"FAULT ({when})"
        right = mark.x > 0.6 * layout.end
        axes[min(n % 2, len(axes) - 1) if len(positions) > 1 else 0].annotate(
            "\n".join(textwrap.wrap(label, 56)), (mark.x, 0.04), xycoords=("data", "axes fraction"),
            xytext=(-4 if right else 4, 0), textcoords="offset points", fontsize=7.5, color="tab:red", va="bottom",
            ha="right" if right else "left", zorder=6,
            bbox={"boxstyle": "round,pad=0.2", "fc": "white", "ec": "tab:red", "alpha": 0.92})
    for ax in axes:
        ax.grid(True, alpha=0.3)
        ax.legend(loc="lower left", fontsize=6.5, framealpha=0.8)
    axes[-1].set_xlim(0.0, layout.end)
    axes[-1].xaxis.set_major_formatter(FuncFormatter(lambda x, _: "" if (t := layout.cycling_time(x)) is None
                                                     else f"{t:g}"))
    axes[-1].set_xlabel("cycling time [s] (cycle / rate); hatched: the loop idled between armings (not to scale)"
                        + (f"; min/max per {layout.end / 1600 * 1e3:.3g} ms" if traces["force_cmd"].decimated else ""))
    fig.legend(handles=[Patch(color=MODE_COLOURS[m], alpha=0.45, label=m.name) for m in Mode], loc="upper center",
               ncol=len(Mode), fontsize=7.5, bbox_to_anchor=(0.5, 1.0 - 0.62 / fig.get_figheight()), frameon=False)
    fig.suptitle(_title(path, meta, layout, traces), fontsize=9.5)
    fig.tight_layout(rect=(0, 0, 1, 1.0 - 0.75 / fig.get_figheight()))
    return fig


def _grouped(marks) -> list[tuple[float, list[str]]]:
    """Events at the same place (a command and what it did in one cycle) as one label."""
    out: list[tuple[float, list[str]]] = []
    for mark in marks:
        if out and abs(out[-1][0] - mark.x) < 1e-12:
            out[-1][1].append(mark.text)
        else:
            out.append((mark.x, [mark.text]))
    return out


def _timing_panel(ax, traces: Mapping[str, Trace]) -> None:
    """Lateness and SYNC -> COMMAND in us (symlog when stalls dwarf the rest), and the
    running counts of cycles without a SENSOR and of overruns on a second axis."""
    import numpy as np

    _draw(ax, traces.get("lateness_us"), lw=0.5, color="tab:green", label="wake-up lateness [us]")
    _draw(ax, traces.get("sync_to_command_us"), lw=0.5, color="tab:olive", label="SYNC -> COMMAND [us]")
    values = np.concatenate([traces[c].y for c in ("lateness_us", "sync_to_command_us") if c in traces] or [[]])
    values = values[np.isfinite(values)]
    if len(values) and np.max(np.abs(values)) > 20 * max(abs(float(np.median(values))), 10.0):
        ax.set_yscale("symlog", linthresh=10)  # the VM's 100 ms stalls beside 20 us wake-ups
    ax.set_ylabel("[us]")
    counts = ax.twinx()
    counts.set_gid("counts")
    for name, colour, label in (("missing_sensors", "tab:gray", "cycles without a SENSOR"),
                                ("overruns", "tab:red", "overruns")):
        if name in traces:
            tr = traces[name]
            last = tr.y[np.isfinite(tr.y)]
            total = int(last[-1]) if len(last) else 0
            counts.step(tr.x, tr.y, where="post", lw=1.0, color=colour, ls="-.", label=f"{label} ({total})",
                        gid=f"count:{name}")
    counts.set_ylabel("count")
    counts.set_ylim(0, 1.15 * max([1] + [int(np.nanmax(traces[n].y)) for n in ("missing_sensors", "overruns")
                                         if n in traces and np.isfinite(traces[n].y).any()]))
    counts.yaxis.get_major_locator().set_params(integer=True)
    counts.legend(loc="upper right", fontsize=6.5, framealpha=0.8)


def _title(path: str, meta: Mapping[str, Any], layout: Layout, traces: Mapping[str, Trace]) -> str:
    import numpy as np

    def total(name: str) -> int:
        y = traces[name].y[np.isfinite(traces[name].y)] if name in traces else np.empty(0)
        return int(y[-1]) if len(y) else 0

    p = Path(path)
    name = p.resolve().name if p.is_dir() else p.name
    head = ", ".join(str(v) for v in (meta.get("plant"), meta.get("controller") and f"{meta['controller']} controller")
                     if v)
    head = f"{head} at {layout.rate_hz:g} Hz: {name}" if head else f"{name} ({layout.rate_hz:g} Hz)"
    armings = len(layout.parts)
    return (f"{head}\n{layout.rows} cycles in {armings} arming{'s' if armings != 1 else ''}, "
            f"{len(layout.faults)} FAULT{'s' if len(layout.faults) != 1 else ''}, "
            f"{total('overruns')} overrun{'s' if total('overruns') != 1 else ''}, "
            f"{total('missing_sensors')} cycles without a SENSOR")
