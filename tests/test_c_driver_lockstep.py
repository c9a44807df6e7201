"""The C driver firmware in the loop: the lockstep HIL bench with ``rig.driver = "c"``.

Real processes on a real pty (tests/rig_runs.py, as tests/test_bench_lockstep.py),
the rig's driver the C core (hil/c_firmware.py) instead of hil/firmware.py. The
lockstep bench is deterministic, so each run is also made with the Python driver
and the two must agree: the same plant trajectory at every SYNC, the same commands,
the same transitions. And on the rig alone (no processes): the watchdog ends a
loop whose COMMANDs stop, and ESTOP latches, as with the Python driver.
"""

from __future__ import annotations

import shutil

import numpy as np
import pytest

from firmware_protocol import Command, Control, ControlRequest, DriverState, EStop, EstopReason, FaultFlags, Sync
from firmware_protocol import host_hello
from hil.config import config_from_mapping
from hil.rig import Rig
from tests.rig_runs import batch_run, daemon_sections, rig_doc, since_release

pytestmark = pytest.mark.skipif(shutil.which("cc") is None, reason="no C compiler (cc) to build the C driver")


def _both(tmp_path, doc: dict, sections: dict, duration_s: float):
    runs = {}
    for driver in ("python", "c"):
        this = {**doc, "rig": {**doc["rig"], "driver": driver}}
        runs[driver] = batch_run(tmp_path / driver, this, sections, duration_s)
    return runs


@pytest.mark.heavy
@pytest.mark.parametrize("controller", ["tuned", "tuned-lqr"])
def test_both_cartpole_laws_balance_through_the_c_driver_as_through_the_python_one(tmp_path, controller):
    doc = rig_doc(lockstep=True, initial={"theta": 0.1}, scenario=[{"kind": "impulse", "at_s": 5.0, "delta_rate": 0.3}])
    sections = daemon_sections(lockstep=True, controller={"gains": controller})
    runs = _both(tmp_path, doc, sections, 9.0)
    (s_py, log_py, truth_py), (s_c, log_c, truth_c) = runs["python"], runs["c"]
    assert s_c["fault"] is None and s_c["mode"] == "STOPPED", s_c["fault"]
    theta = truth_c["sync_x"][:, 1]
    t = since_release(truth_c)
    assert float(np.percentile(np.abs(theta[(t > 3.0) & (t < 5.0)]), 99)) < 0.005  # balanced
    assert float(np.max(np.abs(theta[(t > 8.0) & (t < 9.0)]))) < 0.01  # the impulse ridden out
    # deterministic: the C driver's run is the Python driver's
    n = min(len(truth_py["sync_x"]), len(truth_c["sync_x"]))
    gap = float(np.max(np.abs(truth_py["sync_x"][:n] - truth_c["sync_x"][:n])))
    print(f"{controller}: {n} SYNCs, largest state difference C vs Python {gap:.3g}")
    assert gap == 0.0
    np.testing.assert_array_equal(truth_py["cmd_force"], truth_c["cmd_force"])
    assert list(truth_py["transition_reason"]) == list(truth_c["transition_reason"])


@pytest.mark.heavy
def test_a_reboot_of_the_c_driver_is_seen_and_the_driver_introduced_again(tmp_path):
    doc = rig_doc(initial={"theta": 0.02}, lockstep=True, faults={"driver_reboot_at_s": [2.0]})
    runs = _both(tmp_path, doc, daemon_sections(lockstep=True), 5.0)
    summary, log, truth = runs["c"]
    reasons = [str(r) for r in truth["transition_reason"]]
    assert "reboot" in reasons, reasons
    assert abs(float(truth["transition_t"][reasons.index("reboot")]) - 2.0) < 0.01
    assert summary["fault"]["reason"].startswith("driver rebooted ("), summary["fault"]
    assert summary["mode"] == "FAULT"
    assert reasons == [str(r) for r in runs["python"][2]["transition_reason"]]
    np.testing.assert_array_equal(truth["sync_x"], runs["python"][2]["sync_x"])


# -- on the rig alone --------------------------------------------------------------------------

def _rig(driver: str) -> Rig:
    rig = Rig(config_from_mapping({"rig": {"initial": {"theta": 0.0}, "driver": driver}, "driver": {"lag_ms": 0.0}}))
    rig.boot()
    rig.handle(host_hello())
    rig.handle(Control(ControlRequest.ENABLE))
    return rig


def _cycles(rig: Rig, start: int, count: int, command: bool) -> None:
    for k in range(start, start + count):
        rig.advance_to(rig.step + 10)  # 1 ms at 10 kHz
        rig.handle(Sync(k))
        if command:
            rig.handle(Command(k, 0.2))


@pytest.mark.parametrize("driver", ["c", "python"])
def test_the_watchdog_stops_the_motor_when_commands_stop(driver):
    rig = _rig(driver)
    _cycles(rig, 0, 50, command=True)
    last = rig.firmware.last_fresh_at
    _cycles(rig, 50, 40, command=False)  # SYNCs go on, COMMANDs do not
    fw = rig.firmware
    assert fw.state is DriverState.FAULT and fw.faults == FaultFlags.WATCHDOG
    tripped = [tr for tr in fw.transitions if tr.reason == "watchdog expired"]
    assert len(tripped) == 1 and tripped[0].t == pytest.approx(last + 0.020, abs=1e-4)
    assert fw.applied_force == 0.0 and fw.counters["watchdog_trips"] == 1


@pytest.mark.parametrize("driver", ["c", "python"])
def test_estop_latches_until_reset(driver):
    rig = _rig(driver)
    _cycles(rig, 0, 20, command=True)
    rig.handle(EStop(EstopReason.OPERATOR))
    fw = rig.firmware
    assert fw.state is DriverState.FAULT and fw.faults == FaultFlags.ESTOP_COMMAND
    _cycles(rig, 20, 5, command=True)
    assert fw.state is DriverState.FAULT and fw.applied_force == 0.0  # COMMANDs change nothing
    rig.handle(Control(ControlRequest.ENABLE))
    assert fw.state is DriverState.FAULT  # never straight back to ENABLED
    rig.handle(Control(ControlRequest.RESET_FAULT))
    assert fw.state is DriverState.IDLE and fw.faults == FaultFlags.NONE
    assert [tr.reason for tr in fw.transitions][-2:] == ["estop operator", "reset_fault"]
