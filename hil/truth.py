"""Ground truth of a rig run: what really happened, for tests to compare the host against.

Written as one ``.npz`` (``numpy.load(path)``); every array is named by what
it holds and rig time ``t`` is seconds since the rig became ready:

* ``state_names`` (q then p, the plant's order), ``param_names``,
  ``param_values`` (at start), ``internal_hz``, ``plant``;
* per SYNC: ``sync_t``, ``sync_cycle``, ``sync_x`` (rows x states: the true
  state at the latch), ``sync_motor_force`` (what the motor gave over the
  last step), ``sync_setpoint`` (the clamped set-point), ``sync_cart_counts`` /
  ``sync_pend_counts`` (true accumulated counts), ``sync_cart_wire`` /
  ``sync_pend_wire`` (what SENSOR carried: low 16 bits, glitches included),
  ``sync_state`` (DriverState), ``sync_command_missed``;
* per host COMMAND: ``cmd_t``, ``cmd_cycle``, ``cmd_force`` (as sent),
  ``cmd_fresh`` (1 if applied);
* per state/fault change: ``transition_t``, ``transition_state``,
  ``transition_faults``, ``transition_reason`` (``boot``, ``reboot``: the driver
  rebooted there, its accumulated counts restarting at 0);
* with ``record_steps``, per internal step: ``step_t``, ``step_x`` (state
  after the step), ``step_motor_force`` and ``step_mode`` (0 coast, 1 drive,
  2 brake) used during the step;
* ``release_t``: when the hand let go of the plant (0 without a hold, NaN if never);
* ``summary_json``: the run's summary (the same JSON as ``--summary``).
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

from .strict_json import strict_dumps

_BLOCK_ROWS = 1 << 16


class RowLog:
    """Rows of float64 in preallocated blocks: memory grows by blocks, never per row.

    The compiled stepper writes into :meth:`reserve`'s block directly; Python
    callers use :meth:`append`.
    """

    def __init__(self, columns: int) -> None:
        self.columns = columns
        self.blocks: list[np.ndarray] = []
        self.rows_in_last = _BLOCK_ROWS  # forces a first block

    def reserve(self, rows: int) -> tuple[np.ndarray, int, int]:
        """(block, first free row, rows available there, at most ``rows``)."""
        if self.rows_in_last >= _BLOCK_ROWS:
            self.blocks.append(np.empty((_BLOCK_ROWS, self.columns)))
            self.rows_in_last = 0
        return self.blocks[-1], self.rows_in_last, min(rows, _BLOCK_ROWS - self.rows_in_last)

    def commit(self, rows: int) -> None:
        self.rows_in_last += rows

    def append(self, row: tuple) -> None:
        block, index, _ = self.reserve(1)
        block[index] = row
        self.rows_in_last += 1

    def array(self) -> np.ndarray:
        if not self.blocks:
            return np.empty((0, self.columns))
        return np.concatenate(self.blocks[:-1] + [self.blocks[-1][: self.rows_in_last]])


class TruthRecorder:
    """Collects the ground truth in memory (when enabled) and hands it over at the end of the run.

    Disabled (no truth file asked for), it records nothing, so a long run
    without ``--truth`` does not grow.
    """

    def __init__(self, state_names: tuple[str, ...], enabled: bool, record_steps: bool, log_columns: int) -> None:
        self.state_names = state_names
        self.enabled = enabled
        nx = len(state_names)
        self._sync = RowLog(10 + nx)
        self._commands = RowLog(4)
        self.steps = RowLog(log_columns) if enabled and record_steps else None
        # Row i of the step log is the state after internal step i + 1, for every step the
        # rig ran, held or not (a gap while a hand held the plant made step_t early).
        self.first_logged_step = 1

    def sync(self, t: float, cycle: int, x: list[float], motor_force: float, setpoint: float,
             counts: tuple[int, int], wire: tuple[int, int], state: int, command_missed: bool) -> None:
        if self.enabled:
            self._sync.append((t, cycle, *x, motor_force, setpoint, *counts, *wire, state, command_missed))

    def held(self, x, steps: int, mode: int) -> None:
        """``steps`` internal steps in which a hand held the plant at ``x``."""
        done = 0
        while done < steps:
            block, row, rows = self.steps.reserve(steps - done)
            nx = len(self.state_names)
            block[row:row + rows, :nx] = x
            block[row:row + rows, nx] = 0.0
            block[row:row + rows, nx + 1] = mode
            self.steps.commit(rows)
            done += rows

    def command(self, t: float, cycle: int, force: float, fresh: bool) -> None:
        if self.enabled:
            self._commands.append((t, cycle, force, fresh))

    def arrays(self, transitions: list, h: float) -> dict[str, np.ndarray]:
        nx = len(self.state_names)
        sync = self._sync.array()
        cmd = self._commands.array()
        out = {
            "state_names": np.array(self.state_names),
            "sync_t": sync[:, 0], "sync_cycle": sync[:, 1].astype(np.int64), "sync_x": sync[:, 2:2 + nx],
            "sync_motor_force": sync[:, 2 + nx], "sync_setpoint": sync[:, 3 + nx],
            "sync_cart_counts": sync[:, 4 + nx].astype(np.int64), "sync_pend_counts": sync[:, 5 + nx].astype(np.int64),
            "sync_cart_wire": sync[:, 6 + nx].astype(np.int64), "sync_pend_wire": sync[:, 7 + nx].astype(np.int64),
            "sync_state": sync[:, 8 + nx].astype(np.int64), "sync_command_missed": sync[:, 9 + nx].astype(bool),
            "cmd_t": cmd[:, 0], "cmd_cycle": cmd[:, 1].astype(np.int64), "cmd_force": cmd[:, 2],
            "cmd_fresh": cmd[:, 3].astype(bool),
            "transition_t": np.array([tr.t for tr in transitions], dtype=np.float64),
            "transition_state": np.array([int(tr.state) for tr in transitions], dtype=np.int64),
            "transition_faults": np.array([int(tr.faults) for tr in transitions], dtype=np.int64),
            "transition_reason": np.array([tr.reason for tr in transitions], dtype=str),
        }
        if self.steps is not None:
            log = self.steps.array()
            out["step_t"] = (np.arange(len(log)) + self.first_logged_step) * h
            out["step_x"] = log[:, :nx]
            out["step_motor_force"] = log[:, nx]
            out["step_mode"] = log[:, nx + 1].astype(np.int64)
        return out


def write_npz(path: str | Path, arrays: dict[str, np.ndarray], summary: dict) -> None:
    """Write the ground truth atomically (a reader never sees half a file)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp.npz")
    np.savez(tmp, summary_json=np.array(strict_dumps(summary)), **arrays)
    os.replace(tmp, path)


def read_truth(path: str | Path) -> tuple[dict[str, np.ndarray], dict]:
    """Load a ground-truth file: (arrays by name, summary dict)."""
    with np.load(path) as data:
        arrays = {name: data[name] for name in data.files if name != "summary_json"}
        summary = json.loads(str(data["summary_json"]))
    return arrays, summary
