"""What the scope shows of a run: its description for the clients, and the rows cut to
the screen's rate.

A sample is the telemetry row of one cycle, its values as recorded: every ``step``-th
cycle (``cycle % step == 0``, so two scopes on one run send the same cycles), every row
whose mode differs from the row before (the run's first row, a trip's row: the mode is
never late or hidden on the screen) and, once the run ended, its last row. Beside the
values, what the rows since the last sample would otherwise hide: the largest wake-up
lateness, and how many overran or had no SENSOR. Fields, in order: :meth:`RunView.fields`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..runtime.modes import Mode

MODE_NAMES = {int(m): m.name for m in Mode}

# the aggregates over the rows each sample stands for
AGGREGATES = ("lateness_max_us", "overruns", "missed_sensors")


def _coordinates(plant: str | None, states: list[str]) -> tuple[str, str]:
    """(the actuated coordinate, the unactuated one) of the run's plant; from the plant's
    declaration when it is known here, else the first two coordinates in model order."""
    try:
        import plants

        model = plants.get(str(plant))
        return model.actuated[0], model.unactuated[0]
    except (KeyError, ValueError, ImportError, IndexError, AttributeError):
        positions = [s for s in states if not s.endswith("_dot")] or states
        return positions[0], positions[-1]


def _finite_or_none(value: Any) -> float | None:
    try:
        number = float(value)
    except (TypeError, ValueError):
        return None
    return number if math.isfinite(number) else None


@dataclass
class RunView:
    """A run as the scope presents it, from its sidecar's meta."""

    run: str
    plant: str
    controller: str
    rate_hz: float
    states: list[str]           # the plant's state names (est_<name> columns), model order
    actuated: str               # e.g. x: drawn with the reference
    unactuated: str             # e.g. theta
    units: dict[str, str]
    input_limit: float | None   # the force clamp (N or N m)
    travel_soft_limit: float | None
    angle_window_rad: float | None

    @classmethod
    def from_meta(cls, run: Path, meta: dict[str, Any]) -> "RunView":
        columns = list(meta.get("columns", []))
        states = [c[4:] for c in columns if c.startswith("est_")]
        actuated, unactuated = _coordinates(meta.get("plant"), states)
        units = meta.get("units") if isinstance(meta.get("units"), dict) else {}
        rate = _finite_or_none(meta.get("rate_hz")) or 1000.0
        return cls(run=str(run), plant=str(meta.get("plant", "?")), controller=str(meta.get("controller", "?")),
                   rate_hz=rate, states=states, actuated=actuated, unactuated=unactuated,
                   units={s: str(units.get(f"est_{s}", "")) for s in states} | {
                       "ref": str(units.get("ref", "")), "force_cmd": str(units.get("force_cmd", ""))},
                   input_limit=_finite_or_none(meta.get("input_limit")),
                   travel_soft_limit=_finite_or_none(meta.get("travel_soft_limit")),
                   angle_window_rad=_finite_or_none(meta.get("angle_window_rad")))

    def fields(self) -> list[str]:
        """A sample's fields, in order."""
        return ["cycle", "t", *self.states, "ref", "force_cmd", "force_raw", "mode", "lateness_us",
                "sync_to_command_us", "sensor_ok", *AGGREGATES]

    def describe(self, rate: float) -> dict[str, Any]:
        """The run as the clients get it (strict-JSON-ready)."""
        return {"run": self.run, "name": Path(self.run).name, "plant": self.plant, "controller": self.controller,
                "rate_hz": self.rate_hz, "sample_rate_hz": min(rate, self.rate_hz), "states": self.states,
                "actuated": self.actuated, "unactuated": self.unactuated, "units": self.units,
                "input_limit": self.input_limit, "travel_soft_limit": self.travel_soft_limit,
                "angle_window_rad": self.angle_window_rad, "fields": self.fields(), "modes": MODE_NAMES}


class Decimator:
    """Every ``step``-th cycle of the rows fed in (``step = rate_hz / rate``, at least 1),
    with the aggregates of the rows since the sample before it."""

    def __init__(self, view: RunView, columns: list[str], rate: float) -> None:
        if not rate > 0:
            raise ValueError(f"the sample rate must be positive, got {rate}")
        self.view = view
        self.step = max(1, int(round(view.rate_hz / rate)))
        index = {c: i for i, c in enumerate(columns)}
        wanted = {"cycle": "cycle", **{s: f"est_{s}" for s in view.states}, "ref": "ref", "force_cmd": "force_cmd",
                  "force_raw": "force_raw", "mode": "mode", "lateness_us": "lateness_us",
                  "sync_to_command_us": "sync_to_command_us", "sensor_ok": "sensor_ok"}
        self._take = [(name, index.get(column)) for name, column in wanted.items()]
        self._cycle = index["cycle"]
        self._deadline = index.get("deadline_ns")
        self._mode = index.get("mode")
        self._last_mode = math.nan
        self._unsent: np.ndarray | None = None  # the last row fed, when it was not a sample
        self.deadline_ns = np.empty(0)  # the deadlines of the last feed's samples (ns since the loop's start)
        self._lateness = index.get("lateness_us")
        self._overrun = index.get("overrun")
        self._sensor_ok = index.get("sensor_ok")
        # the aggregates of the rows after the last sample, carried to the next feed
        self._late_max = math.nan
        self._overruns = 0.0
        self._missed = 0.0

    def _column(self, data: np.ndarray, i: int | None, fill: float) -> np.ndarray:
        return data[:, i] if i is not None else np.full(len(data), fill)

    def feed(self, data: np.ndarray) -> np.ndarray:
        """The samples among ``data``'s rows (cycle order): an (n, len(fields)) array."""
        fields = self.view.fields()
        if len(data) == 0:
            return np.empty((0, len(fields)))
        late = self._column(data, self._lateness, math.nan)
        over = self._column(data, self._overrun, 0.0)
        missed = 1.0 - self._column(data, self._sensor_ok, 1.0)
        on_grid = np.mod(data[:, self._cycle], self.step) == 0
        if self._mode is not None:  # every change of mode too, and the run's first row
            mode = data[:, self._mode]
            before = np.concatenate(([self._last_mode], mode[:-1]))
            on_grid |= mode != before
            self._last_mode = float(mode[-1])
        pick = np.flatnonzero(on_grid)
        self._unsent = data[-1].copy() if not on_grid[-1] else None
        if len(pick) == 0:
            self.deadline_ns = np.empty(0)
            self._carry(late, over, missed)
            return np.empty((0, len(fields)))
        starts = np.concatenate(([0], pick[:-1] + 1))
        stop = pick[-1] + 1
        late_max = np.fmax.reduceat(late[:stop], starts)
        overruns = np.add.reduceat(over[:stop], starts)
        misses = np.add.reduceat(missed[:stop], starts)
        late_max[0] = np.fmax(late_max[0], self._late_max)
        overruns[0] += self._overruns
        misses[0] += self._missed
        self._late_max, self._overruns, self._missed = math.nan, 0.0, 0.0
        self._carry(late[stop:], over[stop:], missed[stop:])
        rows = data[pick]
        self.deadline_ns = rows[:, self._deadline] if self._deadline is not None else np.full(len(rows), math.nan)
        out = self._values(rows)
        out[:, -3], out[:, -2], out[:, -1] = late_max, overruns, misses
        return out

    def final(self) -> np.ndarray:
        """The run ended: its last row as a sample too (its cycle, its mode), if it was not
        one, with the aggregates of the rows since the last sample; else no sample."""
        last, self._unsent = self._unsent, None
        if last is None:
            return np.empty((0, len(self.view.fields())))
        rows = last[None, :]
        self.deadline_ns = rows[:, self._deadline] if self._deadline is not None else np.full(1, math.nan)
        out = self._values(rows)
        out[0, -3:] = self._late_max, self._overruns, self._missed
        self._late_max, self._overruns, self._missed = math.nan, 0.0, 0.0
        return out

    def _values(self, rows: np.ndarray) -> np.ndarray:
        """The samples of ``rows``, their aggregate fields left for the caller."""
        out = np.empty((len(rows), len(self.view.fields())))
        col = 0
        for name, i in self._take:
            out[:, col] = rows[:, i] if i is not None else math.nan
            col += 1
            if name == "cycle":
                out[:, col] = rows[:, self._cycle] / self.view.rate_hz  # t: cycling time, s
                col += 1
        return out

    def _carry(self, late: np.ndarray, over: np.ndarray, missed: np.ndarray) -> None:
        if len(late):
            self._late_max = float(np.fmax(self._late_max, np.fmax.reduce(late)))
            self._overruns += float(over.sum())
            self._missed += float(missed.sum())
