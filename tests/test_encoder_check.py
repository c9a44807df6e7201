"""The encoder check with the motor off (`rtctl ctl encoders`), on the lockstep HIL rig
through a real daemon: x and theta as the rig holds them, the driver IDLE the whole time
(the rig's own record of its driver says no ENABLE ever reached it), no force."""

from __future__ import annotations

import re
import subprocess
import sys

import numpy as np
import pytest

from rtctl.harness import DaemonProcess, RigProcess, daemon_config
from rtctl.runtime.modes import Mode
from rtctl.runtime.telemetry import load

from .rig_runs import daemon_sections, rig_doc


@pytest.mark.heavy
def test_the_encoder_check_shows_the_rigs_pose_and_never_enables_the_driver(tmp_path):
    doc = rig_doc(initial={"theta": 0.1, "x": 0.05}, lockstep=True, hold="until_enabled")
    rig = RigProcess(tmp_path, doc, duration_s=300)
    try:
        info = rig.wait_ready()
        config = daemon_config(tmp_path, info, {**daemon_sections(lockstep=True), "rig": {"plant": "cartpole"}})
        daemon = DaemonProcess(tmp_path, config)
        daemon.wait_ready()
        check = subprocess.run([sys.executable, "-m", "rtctl.cli", "ctl", "encoders", "1.0", "--config", str(config)],
                               capture_output=True, text=True, timeout=60)
        daemon.signal()
        rc, _, stderr = daemon.wait()
    finally:
        rig.stop()
    assert check.returncode == 0, check.stdout + check.stderr
    lines = [line for line in check.stdout.splitlines() if line.startswith("x = ")]
    assert len(lines) >= 3, check.stdout
    x, theta = (float(v) for v in re.match(r"x = ([-+.\d]+) m\s+theta = ([-+.\d]+) rad", lines[-1]).groups())
    assert abs(x - 0.05) < 1.0 / 51200 + 1e-9 and abs(theta - 0.1) < 2 * np.pi / 2048
    assert "driver IDLE" in lines[-1] and "mode CHECKING" in lines[-1]
    assert rc == 0, stderr[-2000:]
    truth, summary = rig.truth()
    # the driver's own record: never ENABLED, no COMMAND applied (the rig's ground truth)
    assert not np.any(truth["transition_state"] == 1), truth["transition_reason"]
    assert summary["rig"]["firmware"]["fresh_commands"] == 0
    assert summary["rig"]["firmware"]["sync"] > 100  # it cycled: a SYNC per cycle, a SENSOR each
    log = load(tmp_path / "rig-runs" / "latest")
    checking = log["mode"] == Mode.CHECKING
    assert checking.sum() > 100 and np.all(log["force_cmd"][checking] == 0.0)
    assert np.all(np.isnan(log["sync_to_command_us"][checking]))  # no COMMAND was written in the check
