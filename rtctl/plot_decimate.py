"""A run's columns cut down to what a figure can show, in bounded memory.

A week at 1 kHz is 600 million rows; a figure is about a thousand pixels wide. Each
column is reduced, a segment and a column at a time, to its minimum and maximum in each
of ``bins`` equal stretches of the time axis (:mod:`rtctl.plot_layout`), so a one-cycle
spike survives; the line is drawn through min, max of every bin in turn. A run of no
more than ``4 * bins`` rows is drawn row by row. Counts (cycles without a SENSOR,
overruns) are running sums carried across segments, so their last value per bin is
the step. Memory: one segment's cycle column, the column being read and its axis
positions, plus the bins; never the run.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np

from .plot_layout import Layout
from .runtime.telemetry_files import load

BINS = 1600  # stretches of the axis: more than the figure's pixel columns
COUNTS = {"missing_sensors": ("sensor_ok", lambda v: v == 0.0), "overruns": ("overrun", lambda v: v != 0.0)}


@dataclass
class Trace:
    """A column ready to draw: axis positions and values (NaN where a line breaks)."""

    x: np.ndarray
    y: np.ndarray
    decimated: bool


class _Bins:
    """Running min and max per bin of one column."""

    def __init__(self, bins: int) -> None:
        self.lo = np.full(bins, np.nan)
        self.hi = np.full(bins, np.nan)

    def add(self, index: np.ndarray, values: np.ndarray) -> None:
        if not len(index):
            return
        starts = np.flatnonzero(np.concatenate(([True], index[1:] != index[:-1])))  # index is sorted
        which = index[starts]
        self.lo[which] = np.fmin(self.lo[which], np.fmin.reduceat(values, starts))
        self.hi[which] = np.fmax(self.hi[which], np.fmax.reduceat(values, starts))


def _gap_breaks(layout: Layout, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """NaN between parts (and across missing cycles), so no line is drawn over a gap."""
    if len(x) < 2:
        return x, y
    step = 1.5 / layout.rate_hz
    breaks = np.flatnonzero(np.diff(x) > step) + 1
    return np.insert(x, breaks, np.nan), np.insert(y, breaks, np.nan)


def decimate(stems: Sequence[Path], layout: Layout, columns: Sequence[str],
             bins: int = BINS) -> dict[str, Trace]:
    """The traces of ``columns`` (telemetry columns, or a name of ``COUNTS``) over the run
    in ``stems`` on ``layout``'s axis; a column missing from the run is left out."""
    exact = layout.rows <= 4 * bins
    width = max(layout.end, 1e-9) / bins
    acc = {c: _Bins(bins) for c in columns} if not exact else {}
    rows_of = {c: [] for c in columns} if exact else {}
    xs: list[np.ndarray] = []
    carry = {c: 0.0 for c in COUNTS}
    present: set[str] = set()
    row0 = 0
    for stem in stems:
        cycle = load(stem, columns=["cycle"])["cycle"]
        if not len(cycle):
            continue
        x = layout.x_of_rows(row0, cycle)
        del cycle
        index = None if exact else np.minimum((x / width).astype(np.int64), bins - 1)
        if exact:
            xs.append(x)
        for name in columns:
            source = COUNTS[name][0] if name in COUNTS else name
            try:
                values = load(stem, columns=[source])[source].astype(np.float64, copy=False)
            except KeyError:
                continue
            present.add(name)
            if name in COUNTS:
                values = np.cumsum(COUNTS[name][1](values), dtype=np.float64) + carry[name]
                carry[name] = float(values[-1])
            if exact:
                rows_of[name].append(values)
            else:
                acc[name].add(index, values)
            del values
        row0 += len(x)
    out: dict[str, Trace] = {}
    if exact:
        x = np.concatenate(xs) if xs else np.empty(0)
        for name in columns:
            if name in present and len(rows_of[name]) == len(xs):
                out[name] = Trace(*_gap_breaks(layout, x, np.concatenate(rows_of[name])), decimated=False)
        return out
    centres = (np.arange(bins) + 0.5) * width
    for name in columns:
        if name not in present:
            continue
        b = acc[name]
        y = np.empty(2 * bins)
        y[0::2], y[1::2] = b.lo, b.hi  # an empty bin is NaN: the line breaks there
        if name in COUNTS:
            y[0::2] = b.hi  # a running count: its value at the end of the bin
        out[name] = Trace(np.repeat(centres, 2), y, decimated=True)
    return out
