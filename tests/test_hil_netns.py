"""Private network namespaces: the launcher, joining a rig's namespace, and its ready file."""

from __future__ import annotations

import functools
import json
import os
import subprocess
import sys

import pytest

from firmware_protocol.netns import private_netns_available

pytestmark = pytest.mark.realtime


@functools.lru_cache(maxsize=1)
def _available() -> tuple[bool, str]:
    return private_netns_available()


@pytest.fixture(autouse=True)
def _needs_netns():
    ok, reason = _available()
    if not ok:
        pytest.skip(f"no private network namespace: {reason}")


def _namespace_of(pid: int | str) -> str:
    return os.readlink(f"/proc/{pid}/ns/net")


def test_launcher_runs_the_command_in_a_fresh_namespace_with_multicast_on_lo():
    script = ("import os, subprocess; print(os.readlink('/proc/self/ns/net')); "
              "print(subprocess.run(['ip', 'route', 'show', 'table', 'local'], capture_output=True, text=True).stdout); "
              "print(subprocess.run(['ip', '-o', 'link'], capture_output=True, text=True).stdout)")
    result = subprocess.run([sys.executable, "-m", "hil.netns", "--", sys.executable, "-c", script],
                            capture_output=True, text=True, timeout=60)
    assert result.returncode == 0, result.stderr
    namespace, rest = result.stdout.split("\n", 1)
    assert namespace != _namespace_of("self")
    links = [line for line in rest.splitlines() if ": " in line and "link/" in line]
    assert len(links) == 1 and " lo:" in links[0] and "MULTICAST" in links[0] and "UP" in links[0]


def test_join_enters_the_namespace_of_a_running_process():
    holder = subprocess.Popen([sys.executable, "-m", "hil.netns", "--", "sleep", "30"])
    try:
        for _ in range(200):  # wait until the holder has unshared (its namespace differs from ours)
            if _namespace_of(holder.pid) != _namespace_of("self"):
                break
            subprocess.run(["sleep", "0.01"])
        target = _namespace_of(holder.pid)
        result = subprocess.run([sys.executable, "-m", "hil.netns", "--join", str(holder.pid), "--", "readlink",
                                 "/proc/self/ns/net"], capture_output=True, text=True, timeout=60)
        assert result.returncode == 0, result.stderr
        assert result.stdout.strip() == target != _namespace_of("self")
    finally:
        holder.kill()
        holder.wait(timeout=30)


def test_launcher_without_a_command_is_a_usage_error():
    result = subprocess.run([sys.executable, "-m", "hil.netns"], capture_output=True, text=True, timeout=60)
    assert result.returncode == 2 and "command" in result.stderr


def test_rig_with_netns_announces_its_namespace_in_the_ready_file(tmp_path):
    ready = tmp_path / "ready.json"
    rig = subprocess.Popen([sys.executable, "-m", "hil", "--netns", "--ready-file", str(ready), "--duration", "60",
                            "--quiet"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        from hil.probe import wait_ready

        info = wait_ready(ready, 120, rig)
        assert info["netns_pid"] == rig.pid and info["netns_path"] == f"/proc/{rig.pid}/ns/net"
        assert _namespace_of(rig.pid) != _namespace_of("self")
        assert {"transport", "interface", "channel", "port", "node_id", "plant", "protocol_version"} <= set(info)
        assert (info["interface"], info["channel"], info["port"]) == ("udp_multicast", "239.74.163.2", 43113)
        assert json.loads(ready.read_text()) == info
    finally:
        rig.terminate()
        rig.wait(timeout=60)
    assert rig.returncode == 0
    assert "network namespace of pid" in rig.stdout.read()
