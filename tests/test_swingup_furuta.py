"""The Furuta pendulum starts itself under its motor's torque limit: the HIL rig starts hanging,
the daemon's ``swingup`` swings the pendulum up on the generic runtime and the law catches and
balances it, over the wire, as real processes (lockstep: deterministic; and by hand on the wall
clock from the shipped examples)."""

from __future__ import annotations

import math
import tomllib
from pathlib import Path

import numpy as np
import pytest

import plants
from rtctl.runtime.swing import SWING_ANGLE_LIMIT_RAD
from rtctl.runtime.telemetry import load_meta
from tests.rig_runs import batch_run, daemon_sections, rig_doc
from tests.test_runtime_hil import REPO, retried
from tests.test_swingup_hil import swing_up_by_hand

SHIPPED = tomllib.loads((REPO / "rtctl/tuned/furuta-swingup.toml").read_text())["swingup"]
TORQUE_LIMIT = plants.get("furuta").input_limit[0]
TARGET = 1.3  # the issue's: caught within 1.3x the minimum time from hanging at rest


def _upright(theta: np.ndarray) -> np.ndarray:
    return (theta + math.pi) % (2 * math.pi) - math.pi


def test_the_shipped_swingup_was_designed_under_the_declared_torque_limit_and_states_its_limit():
    from rtctl.design.swingup_limit import swingup_min_time

    assert TORQUE_LIMIT == 1.0
    cert = SHIPPED["certificate"]
    assert SHIPPED["plant"] == "furuta" and cert["force_limit_n"] == TORQUE_LIMIT
    assert all(cert["caught"]) and cert["peak_abs_force_n"] <= TORQUE_LIMIT
    assert cert["peak_abs_x_m"] <= cert["travel_limit_m"]  # the arm within half a turn either way
    limit = swingup_min_time(plants.get("furuta"), force_limit_n=TORQUE_LIMIT, travel_limit_m=cert["travel_limit_m"])
    assert cert["limit_feasible_s"] == limit.feasible_s and cert["limit_infeasible_s"] == limit.infeasible_s
    assert cert["catch_over_limit"] == pytest.approx(cert["worst_catch_s"] / limit.feasible_s)
    # the minimum time is a swing and a half: shorter than the energy law can pump
    assert 1.0 < limit.infeasible_s < limit.feasible_s < cert["worst_catch_s"]
    # the tracked plan: every search and check start of its box caught within the target
    plan = SHIPPED["plan"]
    assert plan["force_limit_n"] == TORQUE_LIMIT and plan["min_time_s"] == limit.feasible_s
    assert plan["certificate"]["check_caught"] == plan["certificate"]["check_starts"] == 24
    assert plan["certificate"]["check_swing_rad"] == plan["start_swing_rad"] > 0.0
    assert plan["certificate"]["catch_over_limit"] < TARGET
    assert plan["certificate"]["check_worst_catch_s"] < TARGET * limit.feasible_s


@pytest.mark.heavy
@pytest.mark.parametrize("method, swing, seed", [("auto", 0.0, 5), ("auto", 0.2, 6), ("energy", 0.0, 5)])
def test_the_lockstep_furuta_rig_swings_up_from_hanging_under_its_torque_limit(tmp_path, method, swing, seed):
    """From hanging at rest the plan is tracked and the law catches within 1.3x the minimum
    time; from a swing beyond the plan's start box (seed 6: 0.12 rad, 0.32 rad/s) and with method energy,
    the energy law swings, later."""
    doc = rig_doc("furuta", lockstep=True, initial="hanging", hold="none")
    doc["rig"].update(initial_seed=seed, hanging_swing_rad=swing, hanging_rate_rad_s=2.5 * swing)
    # the plant's own input limit (controller.force_limit_n = 0): the declared 1 N m
    sections = daemon_sections(lockstep=True, controller={"force_limit_n": 0.0},
                               swingup={"gains": "tuned", "method": method})
    summary, log, truth = batch_run(tmp_path, doc, sections, 10.0, autostart="swingup")
    assert summary["fault"] is None and summary["mode"] == "STOPPED", summary["fault"]
    events = [e["text"] for e in load_meta(Path(summary["files"]["npz"]).parent)["events"]]
    swung = [e for e in events if e.startswith("swinging up")]
    caught = [e for e in events if e.startswith("caught at cycle") and "from the swing" in e]
    assert len(swung) == 1 and len(caught) == 1, events
    tracked = "tracking the" in swung[0]
    if method == "energy":
        assert not tracked and "on the energy law" in swung[0], swung
    elif swing == 0.0:
        assert tracked, swung
    else:
        assert not tracked and "beyond the plan's start 0.1 rad, 0.25 rad/s" in swung[0], swung
    assert "the catch from the swing held 3 s: balancing (a fall now trips)" in events
    after = float(caught[0].split("s after swingup")[0].rsplit(",", 1)[1])
    if tracked:  # within the target of the minimum time, through the encoders and the wire
        assert after < TARGET * float(SHIPPED["plan"]["certificate"]["limit_feasible_s"]), caught
    else:  # the energy law: within a few swings of its certificate's worst start
        assert after < float(SHIPPED["certificate"]["worst_catch_s"]) + 2.5, caught
    theta = truth["sync_x"][:, 1]
    assert abs(float(_upright(theta[0] - math.pi))) < swing + 0.1  # it did start hanging
    last = slice(-2000, None)  # the last 2 s: balanced upright
    assert float(np.max(np.abs(_upright(theta[last])))) < 0.02
    assert float(np.max(np.abs(theta - theta[0]))) < SWING_ANGLE_LIMIT_RAD
    assert float(np.max(np.abs(truth["sync_x"][:, 0]))) < SHIPPED["certificate"]["travel_limit_m"]
    torque = log["force_cmd"]
    assert float(np.max(np.abs(torque))) <= TORQUE_LIMIT + 1e-9
    swinging = log["mode"] == 7
    assert swinging.sum() > 1000 and np.any(np.abs(torque[swinging]) > 0.95 * TORQUE_LIMIT)


@pytest.mark.realtime
@retried()
def test_the_shipped_furuta_examples_swing_up_by_hand_on_the_wall_clock(tmp_path):
    """hil/examples/furuta-serial-hanging.toml and rtctl/examples/rig-furuta-serial.toml as a
    user runs them: `ctl arm`, a pause, `ctl swingup`: the plan is tracked and the law catches."""
    swinging = swing_up_by_hand(tmp_path, "hil/examples/furuta-serial-hanging.toml",
                                "rtctl/examples/rig-furuta-serial.toml")
    assert swinging["mode"] == "SWINGING" and swinging["swing"]["law"] == "plan", swinging
