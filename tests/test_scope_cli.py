"""``python -m rtctl.scope`` as the daemon starts it: its line of URLs, its place off the
loop's CPU, its exit statuses."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
from pathlib import Path

import pytest

from tests.test_scope_live import ScopeProcess


def _scope(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "rtctl.scope", *args], capture_output=True, text=True, timeout=60)


@pytest.mark.skipif(len(os.sched_getaffinity(0)) < 2, reason="needs two CPUs to leave one to the loop")
def test_every_thread_runs_off_the_loop_cpu_at_nice_10(tmp_path):
    loop_cpu = max(os.sched_getaffinity(0))
    config = tmp_path / "rig.toml"
    config.write_text(f'[telemetry]\npath = "runs"\n[realtime]\ncpu_affinity = [{loop_cpu}]\n')
    scope = ScopeProcess(tmp_path / "runs" / "latest", "--config", str(config))
    try:
        tasks = list(Path(f"/proc/{scope.proc.pid}/task").iterdir())
        assert len(tasks) >= 3  # the follower, the servers: every one placed
        for task in tasks:
            assert loop_cpu not in os.sched_getaffinity(int(task.name)), task.name
            assert os.getpriority(os.PRIO_PROCESS, int(task.name)) >= 10
            assert os.sched_getscheduler(int(task.name)) == os.SCHED_OTHER
        assert scope.status()["state"] == "waiting"
    finally:
        rc, stderr = scope.stop()
    assert rc == 0 and f"off the loop's CPUs [{loop_cpu}] (realtime.cpu_affinity of {config})" in stderr


def test_bad_input_is_refused_with_its_reason(tmp_path):
    missing = _scope("--config", str(tmp_path / "nope.toml"))
    assert missing.returncode == 2 and "nope.toml' not found" in missing.stderr
    assert missing.stdout == ""
    rate = _scope(str(tmp_path), "--rate", "0")
    assert rate.returncode == 2 and "--rate must be a positive number" in rate.stderr
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        busy = _scope(str(tmp_path), "--port", str(taken.getsockname()[1]), "--foxglove-port", "-1")
    assert busy.returncode == 1 and "cannot serve on 127.0.0.1" in busy.stderr
