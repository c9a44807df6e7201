"""What a run directory records (events.jsonl with every operator command and its peer,
each mode change, each fault with its reason; provenance.json with the files as used),
the log's priorities for journald, and the answers of commands taken in FAULT.
In this process, against the minimal responder on python-can's virtual bus."""

from __future__ import annotations

import hashlib
import json
import os
import sys
import threading
import time
import uuid
from pathlib import Path

import can
import pytest

import firmware_protocol as fp
from rtctl.config import config_from_mapping
from rtctl.controller.gains import TUNED_DIR
from rtctl.runtime.ctl import send_command
from rtctl.runtime.daemon import Daemon
from rtctl.runtime.journal import DaemonLog
from rtctl.runtime.link import CanLink
from rtctl.runtime.telemetry_files import load_meta
from rtctl.responder import MinimalResponder
from tests.wall_clock import LOGIC_NOT_TIMING


@pytest.fixture
def bus_channel():
    channel = f"test-{uuid.uuid4().hex}"
    responder = MinimalResponder(can.Bus(interface="virtual", channel=channel), pend_counts=3)
    serving = responder.start_thread()
    yield channel, responder
    responder.stop()
    serving.join(2.0)
    responder.bus.shutdown()


def _config(tmp_path: Path, channel: str):
    return config_from_mapping({
        "transport": {"interface": "virtual", "channel": channel}, "controller": {"gains": "tuned"},
        "loop": {"rate_hz": 500.0, **LOGIC_NOT_TIMING},
        "telemetry": {"path": str(tmp_path / "runs"), "ring_rows": 4096},
        "daemon": {"socket": str(tmp_path / "ctl" / "rtctl.sock")}})


def _operator(daemon: Daemon, script: list[tuple[str, object]], replies: list[dict], states: list) -> threading.Thread:
    """A thread that waits for the socket, then sends ``script`` at a human's pace."""
    def run() -> None:
        path = daemon.cfg.daemon.socket
        deadline = time.monotonic() + 10.0
        while time.monotonic() < deadline and not (Path(path).exists() and daemon.loop is not None
                                                   and daemon.loop.introduced):
            time.sleep(0.02)
        for cmd, arg in script:
            reply = send_command(path, cmd, arg)
            replies.append(reply)
            time.sleep(0.25)
            status = send_command(path, "status")
            settle = time.monotonic() + 5.0  # a loaded machine: the first SENSOR may come later
            while cmd == "encoders" and status["driver"]["state"] == "unknown" and time.monotonic() < settle:
                time.sleep(0.05)
                status = send_command(path, "status")
            states.append((cmd, status))
        daemon.signals.requested.set()  # the operator's SIGTERM, without a signal

    thread = threading.Thread(target=run)
    thread.start()
    return thread


@pytest.fixture
def recorded(tmp_path, bus_channel):
    channel, responder = bus_channel
    cfg = _config(tmp_path, channel)
    config_file = tmp_path / "rig.toml"
    config_file.write_text("# the rig config as the operator wrote it\n[loop]\nrate_hz = 500.0\n")
    daemon = Daemon(cfg, link_factory=lambda transport, node: CanLink(
        transport, node, bus=can.Bus(interface="virtual", channel=channel)),
        say=lambda line: None, config_path=config_file)
    replies: list[dict] = []
    states: list = []
    script = [("encoders", None), ("stop", None), ("arm", None), ("setpoint", 0.05), ("estop", None),
              ("setpoint", 0.02), ("stop", None), ("bogus", None)]
    started = time.time()
    operator = _operator(daemon, script, replies, states)
    summary = daemon.serve(duration_s=20.0, with_socket=True)
    operator.join(20.0)
    run_dir = Path(summary["run_dir"])
    events = [json.loads(line) for line in (run_dir / "events.jsonl").read_text().splitlines()]
    return {"run_dir": run_dir, "events": events, "replies": replies, "states": states, "started": started,
            "config_file": config_file, "summary": summary}


def test_every_operator_command_is_recorded_with_its_peer_and_answer(recorded):
    commands = [e for e in recorded["events"] if e["kind"] == "command"]
    assert [e["cmd"] for e in commands] == ["encoders", "stop", "arm", "setpoint", "estop", "setpoint", "stop",
                                            "bogus"]
    assert all(e["peer"]["pid"] == os.getpid() and e["peer"]["uid"] == os.getuid() for e in commands)
    assert [e["ok"] for e in commands] == [True, True, True, True, True, True, True, False]
    assert commands[3]["arg"] == 0.05
    assert "unknown command" in commands[-1]["reply"]
    assert all(isinstance(e["t_unix"], float) and e["t_unix"] >= recorded["started"] for e in recorded["events"])


def test_mode_changes_and_faults_are_recorded_with_their_kind(recorded):
    events = recorded["events"]
    modes = [(e["from"], e["to"]) for e in events if e["kind"] in ("mode", "fault")]
    assert modes == [("IDLE", "CHECKING"), ("CHECKING", "STOPPED"), ("STOPPED", "ARMED"), ("ARMED", "FAULT")]
    fault = next(e for e in events if e["kind"] == "fault")
    assert fault["reason"] == "e-stop from the operator"
    cycles = [e["cycle"] for e in events]
    assert cycles == sorted(cycles)


def test_commands_in_fault_say_what_they_did(recorded):
    replies = recorded["replies"]
    in_fault_setpoint, in_fault_stop = replies[5], replies[6]
    assert in_fault_setpoint["ok"] and "FAULT" in in_fault_setpoint["did"] and "nothing moves" in in_fault_setpoint["did"]
    assert in_fault_stop["ok"] and "FAULT stays latched" in in_fault_stop["did"]
    assert "kept" in replies[3]["did"]  # a set point while ARMED acts once the law runs


def test_the_encoder_check_cycles_with_the_driver_idle_and_shows_the_counts(recorded):
    cmd, status = recorded["states"][0]
    assert cmd == "encoders" and status["mode"] == "CHECKING"
    assert status["driver"]["state"] == "IDLE"
    assert status["counts"] == {"cart": 0, "pend": 3}
    assert status["state"]["theta"]["value"] == pytest.approx(3 * 2 * 3.141592653589793 / 2048, abs=1e-9)


def test_the_run_keeps_the_files_it_used_with_their_hashes(recorded):
    run_dir = recorded["run_dir"]
    provenance = json.loads((run_dir / "provenance.json").read_text())
    roles = {f["role"]: f for f in provenance["files"]}
    assert set(roles) == {"rig_config", "controller", "effective_config"}
    for entry in roles.values():
        copy = run_dir / entry["copy"]
        assert hashlib.sha256(copy.read_bytes()).hexdigest() == entry["sha256"]
    assert (run_dir / roles["rig_config"]["copy"]).read_text() == recorded["config_file"].read_text()
    assert roles["controller"]["path"] == str((TUNED_DIR / "cartpole.toml").resolve())
    assert "rate_hz = 500.0" in (run_dir / roles["effective_config"]["copy"]).read_text()
    assert provenance["rtctl_version"] and provenance["packages"]["numba"]
    meta = load_meta(run_dir)
    assert meta["provenance"]["files"] == provenance["files"]
    starts = meta["clock_starts"]
    assert starts and meta["start_unix_ns"] == starts[0]["start_unix_ns"]
    assert abs(starts[0]["start_unix_ns"] * 1e-9 - recorded["started"]) < 15.0


def test_journald_reads_the_priority_of_each_line(tmp_path, monkeypatch):
    """Under systemd (stderr is the journal stream) a FAULT is filed at err, a refused
    real-time setting at warning, the rest at info."""
    stream = open(tmp_path / "stderr", "w")
    st = os.fstat(stream.fileno())
    monkeypatch.setenv("JOURNAL_STREAM", f"{st.st_dev}:{st.st_ino}")
    monkeypatch.setattr(sys, "stderr", stream)
    log = DaemonLog()
    log.start()
    import logging

    log.log(logging.ERROR, "rtctl daemon: FAULT at cycle 12: e-stop from the operator")
    log.log(logging.WARNING, "rtctl: warning: real-time setting sched_fifo refused: not permitted")
    log.log(logging.INFO, "rtctl daemon: armed")
    log.close()
    stream.close()
    lines = (tmp_path / "stderr").read_text().splitlines()
    assert lines == ["<3>rtctl daemon: FAULT at cycle 12: e-stop from the operator",
                     "<4>rtctl: warning: real-time setting sched_fifo refused: not permitted",
                     "<6>rtctl daemon: armed"]


def test_without_journald_the_lines_are_plain(tmp_path, monkeypatch):
    stream = open(tmp_path / "stderr", "w")
    monkeypatch.delenv("JOURNAL_STREAM", raising=False)
    monkeypatch.setattr(sys, "stderr", stream)
    log = DaemonLog()
    import logging

    log.log(logging.ERROR, "rtctl daemon: FAULT")
    log.close()  # never started: close writes what is queued
    stream.close()
    assert (tmp_path / "stderr").read_text() == "rtctl daemon: FAULT\n"


def test_an_event_file_that_cannot_be_written_is_a_failure_with_its_reason(tmp_path):
    failures: list[str] = []
    log = DaemonLog(say=lambda line: None, on_error=failures.append)
    log.open_events(tmp_path / "no-such-dir" / "events.jsonl")
    log.start()
    log.log(20, "x", {"kind": "note", "text": "x"})
    log.close()
    assert len(failures) == 1 and failures[0].startswith("events: cannot open") and "no-such-dir" in failures[0]


def test_the_log_never_blocks_its_caller(tmp_path):
    """A sink that hangs (a full pipe to journald) holds up the writer thread only."""
    release = threading.Event()
    log = DaemonLog(say=lambda line: release.wait(10.0))
    log.start()
    caller = threading.Thread(target=lambda: [log.log(20, f"line {i}") for i in range(20_000)])
    caller.start()
    caller.join(60.0)  # a blocking put would hang here until the sink is released
    returned = not caller.is_alive()
    release.set()
    caller.join()
    log.close()
    assert returned
    assert log.dropped > 0  # the bounded queue dropped, and counted, what did not fit
