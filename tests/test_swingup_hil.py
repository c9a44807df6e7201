"""The rig swings itself up: the HIL rig starts hanging, the daemon's ``swingup`` swings the
pendulum up and the law catches and balances it, over the wire, as real processes.

The lockstep bench (deterministic, the default set) judges the swing against the shipped
swing-up's certificate; the wall-clock run (``realtime``) starts from the shipped examples
by hand, `ctl arm`, a pause, `ctl swingup`, as docs/swing-up.md says."""

from __future__ import annotations

import math
import time
import tomllib
from pathlib import Path

import numpy as np
import pytest

from rtctl.harness import DaemonProcess, RigProcess
from rtctl.placement import machine_plan
from rtctl.runtime.swing import SWING_ANGLE_LIMIT_RAD
from rtctl.runtime.telemetry import load_meta
from tests.rig_runs import batch_run, daemon_sections, rig_doc, shipped_examples
from tests.test_runtime_hil import REPO, caught_and_balancing, ctl, retried, status

SHIPPED = tomllib.loads((REPO / "rtctl/tuned/cartpole-swingup.toml").read_text())["swingup"]


def _upright(theta: np.ndarray) -> np.ndarray:
    """The angle modulo a turn, zero upright."""
    return (theta + math.pi) % (2 * math.pi) - math.pi


# the target: caught within 1.3x the minimum time from hanging at rest to upright
TRACK_TARGET = 1.3


@pytest.mark.heavy
@pytest.mark.parametrize("method, swing", [("auto", 0.0), ("auto", 0.2), ("energy", 0.0)])
def test_the_lockstep_rig_swings_up_from_hanging_and_balances(tmp_path, method, swing):
    """The shipped swing-up tracks its plan (auto), from hanging at rest and from a random swing in the
    box it was designed for (up to 0.2 rad, 0.5 rad/s); the energy law (method energy) as before."""
    doc = rig_doc(lockstep=True, initial="hanging", hold="none")
    doc["rig"].update(initial_seed=3, hanging_swing_rad=swing, hanging_rate_rad_s=2.5 * swing)
    sections = daemon_sections(lockstep=True, swingup={"gains": "tuned", "method": method})
    summary, log, truth = batch_run(tmp_path, doc, sections, 12.0, autostart="swingup")
    assert summary["fault"] is None and summary["mode"] == "STOPPED", summary["fault"]
    events = [e["text"] for e in load_meta(Path(summary["files"]["npz"]).parent)["events"]]
    swung = [e for e in events if e.startswith("swinging up")]
    caught = [e for e in events if e.startswith("caught at cycle") and "from the swing" in e]
    assert len(swung) == 1 and len(caught) == 1, events
    assert ("tracking the" in swung[0]) == (method == "auto"), swung
    band = SHIPPED["catch"]["tuned"]  # the law's catch band, as the file gives it
    assert f"the angle {band['lead_s']:.2f} s ahead within {band['band_rad']:.2f} rad" in swung[0], swung
    assert "the catch from the swing held 3 s: balancing (a fall now trips)" in events
    after = float(caught[0].split("s after swingup")[0].rsplit(",", 1)[1])
    if method == "auto":  # within the target of the certificate's limit, through the encoders and the wire
        assert after < TRACK_TARGET * float(SHIPPED["plan"]["certificate"]["limit_feasible_s"]), caught
    else:  # about as soon as the certificate's worst start (on the exact state at 1 kHz)
        assert after < float(SHIPPED["certificate"]["worst_catch_s"]) + 1.0, caught
    theta, x = truth["sync_x"][:, 1], truth["sync_x"][:, 0]
    assert abs(float(_upright(theta[0] - math.pi))) < swing + 0.1  # it did start hanging
    last = slice(-2000, None)  # the last 2 s: balanced upright, whichever turn it came up on
    assert float(np.max(np.abs(_upright(theta[last])))) < 0.01
    assert float(np.max(np.abs(x))) < 0.42  # the soft limit held all along
    assert float(np.max(np.abs(theta - theta[0]))) < SWING_ANGLE_LIMIT_RAD
    forces = log["force_cmd"]
    assert float(np.max(np.abs(forces))) <= 6.0 + 1e-9
    swinging = log["mode"] == 7
    assert swinging.sum() > 3000 and np.any(np.abs(forces[swinging]) > 5.9)  # the swing used the clamp


def swing_up_by_hand(tmp_path: Path, hil_example: str, rig_example: str) -> dict:
    """The shipped examples as a user runs them: the rig, the daemon, `ctl arm`, a pause,
    `ctl swingup`; caught and balancing, then SIGTERM. The status while swinging; asserts the
    run started hanging and ended upright, the daemon's exit 0."""
    hil_doc, rig_cfg, config = shipped_examples(tmp_path, hil_example, rig_example)
    rig = RigProcess(tmp_path, hil_doc, duration_s=120, preexec=machine_plan().rig_preexec())
    try:
        info = rig.wait_ready()
        daemon = DaemonProcess(tmp_path, config, netns_pid=info.get("netns_pid"))
        daemon.wait_ready()
        assert ctl(config, "arm").returncode == 0
        time.sleep(1.0)  # at human speed
        started = ctl(config, "swingup")
        assert started.returncode == 0, started.stderr
        sock = rig_cfg["daemon"]["socket"]
        swinging = status(sock)
        caught_and_balancing(sock, 20.0)
        daemon.signal()
        rc, stdout, stderr = daemon.wait()
    finally:
        rig.stop()
    assert rc == 0, stderr[-2000:]
    truth, _ = rig.truth()
    theta = truth["sync_x"][:, 1]
    assert abs(float(theta[0]) - math.pi) < 0.1
    assert float(np.max(np.abs(_upright(theta[-1000:])))) < 0.02
    return swinging


@pytest.mark.realtime
@retried()
def test_the_shipped_examples_swing_up_by_hand_on_the_wall_clock(tmp_path):
    swinging = swing_up_by_hand(tmp_path, "hil/examples/cartpole-serial-hanging.toml",
                                "rtctl/examples/rig-cartpole-serial.toml")
    assert swinging["mode"] == "SWINGING", swinging
    assert swinging["swing"]["retries_left"] == 3 and 0.0 <= swinging["swing"]["since_s"] < 5.0
    assert swinging["swing"]["law"] == "plan"  # the shipped example tracks the shipped plan


@pytest.mark.realtime
@retried(2)
def test_rtctl_demo_from_hanging_swings_up_and_balances_with_the_law_and_the_peer(tmp_path):
    import json
    import subprocess
    import sys

    out = tmp_path / "demo"
    done = subprocess.run([sys.executable, "-m", "rtctl.cli", "demo", "--from", "hanging", "--out", str(out)],
                          capture_output=True, text=True, timeout=600)
    made = out / "cartpole-from-hanging-demo.json"
    assert made.exists(), done.stdout[-2000:] + done.stderr[-2000:]
    report = json.loads(made.read_text())
    print(f"rtctl demo --from hanging: {report['wall_s']:.0f} s wall")
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-2000:]
    assert [run["controller"] for run in report["runs"]] == ["tuned", "tuned-lqr"]
    assert all(run["balanced"] and run["caught_s"] < 10.0 for run in report["runs"]), report["runs"]
    for name in ("tuned", "tuned-lqr", "comparison"):
        assert (out / f"cartpole-from-hanging-{name}.png").stat().st_size > 10_000
