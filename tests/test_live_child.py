"""The daemon's live view ([live]): rtctl scope started as its child on the run, serving
the page while the loop runs, gone after the stop; a scope that cannot start is a warning,
never a trip. On the lockstep HIL rig through a real daemon."""

from __future__ import annotations

import json
import os
import socket
import time
import urllib.request

from rtctl.harness import DaemonProcess, RigProcess, daemon_config
from rtctl.runtime.ctl import send_command

from .rig_runs import daemon_sections, rig_doc


def _run(tmp_path, live: dict) -> tuple[dict, str, int, str]:
    rig = RigProcess(tmp_path, rig_doc(lockstep=True, hold="until_enabled"), duration_s=300)
    try:
        info = rig.wait_ready()
        sections = {**daemon_sections(lockstep=True), "rig": {"plant": "cartpole"}, "live": live}
        config = daemon_config(tmp_path, info, sections)
        daemon = DaemonProcess(tmp_path, config)
        daemon.wait_ready()
        status = send_command(str(tmp_path / "rig.sock"), "status")
        page = ""
        if status["live"] and status["live"]["urls"]:
            with urllib.request.urlopen(status["live"]["urls"][0], timeout=10) as reply:
                page = reply.read().decode()
        daemon.signal()
        rc, _, stderr = daemon.wait()
    finally:
        rig.stop()
    return status, page, rc, stderr


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return True


def test_the_daemon_serves_the_live_view_while_it_runs_and_stops_it(tmp_path):
    status, page, rc, stderr = _run(tmp_path, {"enabled": True, "http_port": 0, "foxglove_port": 0})
    live = status["live"]
    assert live["running"], live
    assert any(u.startswith("http://127.0.0.1:") for u in live["urls"]) and any(u.startswith("ws://") for u in
                                                                                 live["urls"])
    assert "<html" in page.lower()
    assert rc == 0, stderr[-2000:]
    deadline = time.monotonic() + 10
    while _alive(live["pid"]) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not _alive(live["pid"])  # the daemon stopped its child
    events = [json.loads(line) for line in (tmp_path / "rig-runs" / "latest" / "events.jsonl").read_text().splitlines()]
    assert any(e["text"].startswith("live view: http://") for e in events)


def test_a_live_view_that_cannot_start_is_a_warning_not_a_trip(tmp_path):
    # a port another program holds: the scope cannot serve, the daemon goes on
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        status, _, rc, stderr = _run(tmp_path, {"enabled": True, "http_port": taken.getsockname()[1],
                                                "foxglove_port": -1})
    assert status["mode"] == "IDLE" and status["fault"] is None
    assert rc == 0, stderr[-2000:]
    assert "warning: the live view" in stderr
