"""Every signal whose default action would end the daemon, in every mode, in this process.

The rule (:mod:`rtctl.runtime.daemon_signals`): SIGTERM, SIGINT, SIGHUP and SIGQUIT stop
safely (force 0, driver disabled, telemetry and summary written); SIGUSR1 and SIGUSR2 are
ignored and said in the events; SIGPIPE is ignored. The daemon runs in this process's main
thread against the minimal responder on python-can's in-process ``virtual`` bus; a helper
thread brings it into the mode through its own request handler, then signals this process.
The loop is paced slowly with its overrun and SENSOR limits wide, so the machine's load
cannot trip it.
"""

from __future__ import annotations

import asyncio
import os
import signal
import threading
import time
import uuid
from pathlib import Path

import can
import pytest

import firmware_protocol as fp
from rtctl.config import config_from_mapping
from rtctl.responder import MinimalResponder
from rtctl.runtime.daemon import Daemon
from rtctl.runtime.daemon_signals import NOTED_SIGNALS, STOP_SIGNALS, StopSignals
from rtctl.runtime.link import CanLink
from rtctl.runtime.modes import Mode
from tests.wall_clock import LOGIC_NOT_TIMING

MODES = [Mode.IDLE, Mode.ARMED, Mode.CATCHING, Mode.RUNNING, Mode.STOPPED, Mode.FAULT]
_STEPS = {  # the operator's commands that lead from IDLE into each mode
    Mode.IDLE: [], Mode.ARMED: ["arm"], Mode.CATCHING: ["arm", "start"], Mode.RUNNING: ["arm", "start"],
    Mode.STOPPED: ["arm", "stop"], Mode.FAULT: ["arm", "estop"],
}


@pytest.fixture
def rig(tmp_path):
    channel = f"test-{uuid.uuid4().hex}"
    responder = MinimalResponder(can.Bus(interface="virtual", channel=channel))
    serving = responder.start_thread()
    cfg = config_from_mapping({
        "transport": {"interface": "virtual", "channel": channel}, "controller": {"gains": "tuned"},
        "loop": {"rate_hz": 200.0, **LOGIC_NOT_TIMING},
        "safety": {"catch_timeout_s": 120.0},
        "telemetry": {"path": str(tmp_path / "runs"), "ring_rows": 4096},
        "daemon": {"socket": str(tmp_path / "ctl" / "rtctl.sock")}})
    signals = StopSignals().install()
    try:
        yield cfg, responder, signals, channel
    finally:
        signals.restore()
        responder.stop()
        serving.join(2.0)
        responder.bus.shutdown()


def _operator(daemon: Daemon, responder: MinimalResponder, mode: Mode, then) -> tuple[threading.Thread, list]:
    """A thread that waits for the daemon to be ready, commands it into ``mode`` and calls
    ``then()``; what went wrong, if anything, lands in the returned list."""
    problems: list[str] = []
    # a pendulum outside the catch window stays in CATCHING; a few counts off upright is caught
    responder.pend_counts = 200 if mode == Mode.CATCHING else 3

    def act() -> None:
        try:
            deadline = time.monotonic() + 30.0
            while not any(e["text"].startswith("ready:") for e in daemon.events):
                if time.monotonic() > deadline:
                    raise AssertionError("the daemon was not ready within 30 s")
                time.sleep(0.01)
            for cmd in _STEPS[mode]:
                reply = asyncio.run(daemon.handle_request({"cmd": cmd}))
                assert reply["ok"], reply
            while daemon.loop.mode != mode:
                if time.monotonic() > deadline:
                    raise AssertionError(f"not in {mode.name} within 30 s: {daemon.loop.mode.name}")
                time.sleep(0.01)
            start = daemon.loop.k
            while daemon.loop.cycling and daemon.loop.k < start + 20:
                time.sleep(0.01)  # a few cycles in the mode before the signal
            then()
        except BaseException as exc:  # noqa: BLE001 - reported to the test, and the daemon stopped
            problems.append(f"{type(exc).__name__}: {exc}")
            os.kill(os.getpid(), signal.SIGTERM)

    thread = threading.Thread(target=act, name="operator")
    thread.start()
    return thread, problems


@pytest.mark.parametrize("mode", MODES, ids=lambda m: m.name)
@pytest.mark.parametrize("sig", STOP_SIGNALS, ids=lambda s: s.name)
def test_a_stop_signal_in_any_mode_is_the_safe_stop(rig, mode, sig):
    cfg, responder, signals, channel = rig
    daemon = Daemon(cfg, signals=signals, say=lambda text: None,
                    link_factory=lambda transport, node: CanLink(transport, node,
                                                                 bus=can.Bus(interface="virtual", channel=channel)))
    thread, problems = _operator(daemon, responder, mode, lambda: os.kill(os.getpid(), sig))
    summary = daemon.serve(duration_s=60.0)
    thread.join(10.0)
    assert not problems, problems
    texts = [e["text"] for e in daemon.events]
    assert f"{sig.name}: the safe stop" in texts, texts
    assert summary["stopped_by"] == sig.name
    expected = {Mode.IDLE: "IDLE", Mode.FAULT: "FAULT"}.get(mode, "STOPPED")
    assert summary["mode"] == expected
    time.sleep(0.05)  # the responder's thread has handled the last frames
    assert responder.state != fp.DriverState.ENABLED  # the motor is off
    if mode in (Mode.ARMED, Mode.CATCHING, Mode.RUNNING):
        assert responder.commands and responder.commands[-1] == 0.0  # the last COMMAND was zero force
    run_dir = Path(summary["run_dir"])
    assert (run_dir / "summary.json").exists() and summary["files"].get("npz")
    assert not Path(cfg.daemon.socket).exists()  # the socket was removed


@pytest.mark.parametrize("mode", MODES, ids=lambda m: m.name)
def test_usr1_usr2_and_pipe_are_ignored_in_any_mode_and_said(rig, mode):
    cfg, responder, signals, channel = rig
    daemon = Daemon(cfg, signals=signals, say=lambda text: None,
                    link_factory=lambda transport, node: CanLink(transport, node,
                                                                 bus=can.Bus(interface="virtual", channel=channel)))
    seen: dict[str, object] = {}

    def ignored_then_stop() -> None:
        before = daemon.loop.k
        for sig in (*NOTED_SIGNALS, signal.SIGPIPE):
            os.kill(os.getpid(), sig)
        deadline = time.monotonic() + 10.0
        while sum("ignored" in e["text"] for e in daemon.events) < len(NOTED_SIGNALS):
            if time.monotonic() > deadline:
                break
            time.sleep(0.01)
        if daemon.loop.cycling:
            while daemon.loop.k < before + 40 and time.monotonic() < deadline:
                time.sleep(0.01)
        seen.update(mode=daemon.loop.mode, cycles=daemon.loop.k - before, fault=daemon.loop.supervisor.fault)
        os.kill(os.getpid(), signal.SIGTERM)

    thread, problems = _operator(daemon, responder, mode, ignored_then_stop)
    summary = daemon.serve(duration_s=60.0)
    thread.join(10.0)
    assert not problems, problems
    assert seen["mode"] == mode  # nothing changed
    if mode in (Mode.ARMED, Mode.CATCHING, Mode.RUNNING):
        assert seen["cycles"] >= 40 and seen["fault"] is None  # still cycling, supervised
    texts = [e["text"] for e in daemon.events]
    for sig in NOTED_SIGNALS:
        assert any(t.startswith(f"{sig.name} ignored") for t in texts), texts
    assert summary["stopped_by"] == "SIGTERM"
