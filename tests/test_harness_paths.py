"""The harness (what `rtctl demo` and the benches start) writes configs whose paths hold
wherever the process reading them resolves relative ones: `rtctl demo` with its default,
relative `--out demo-out` used to hand the daemon `demo-out/x/rig.sock`, which the daemon
(resolving against the config file's directory) made `demo-out/x/demo-out/x/rig.sock`."""

from __future__ import annotations

from pathlib import Path

from rtctl.config import load_config
from rtctl.harness import daemon_config


def test_a_relative_workdir_gives_the_daemon_the_paths_the_caller_means(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    workdir = Path("demo-out") / "cartpole-tuned"
    workdir.mkdir(parents=True)
    info = {"transport": "serial", "serial_path": "/dev/null"}
    cfg = load_config(daemon_config(workdir, info, {}))
    from rtctl.harness import socket_path

    # there, or (a deep pytest tmp path) in a short directory of its own: never a relative path
    assert Path(cfg.daemon.socket) == socket_path(tmp_path / "demo-out" / "cartpole-tuned", "rig.sock")
    assert Path(cfg.daemon.socket).is_absolute()
    assert Path(cfg.telemetry.path) == tmp_path / "demo-out" / "cartpole-tuned" / "rig-runs"


def test_a_rig_either_makes_its_own_namespace_or_joins_one(tmp_path):
    import pytest

    from rtctl.harness import LIVE, RigProcess

    before = set(LIVE)
    with pytest.raises(ValueError, match="not both"):
        RigProcess(tmp_path, {"rig": {"plant": "cartpole"}}, duration_s=1, netns=True, join_netns_pid=1)
    assert set(LIVE) == before  # refused before anything started


def test_a_deep_workdir_gets_its_sockets_where_a_unix_socket_fits(tmp_path):
    """`rtctl demo --out` under a deep directory (pytest's own tmp paths are 110+ characters
    with the demo's subdirectories) failed with 'AF_UNIX path too long' and a traceback."""
    import socket

    from rtctl.harness import SOCKET_PATH_MAX, socket_path

    deep = tmp_path / ("d" * 60) / "cartpole-from-hanging-tuned-lqr"
    deep.mkdir(parents=True)
    assert len(str(deep / "rig.sock")) > SOCKET_PATH_MAX
    path = socket_path(deep, "rig.sock")
    assert len(str(path)) <= SOCKET_PATH_MAX and path.name == "rig.sock"
    assert socket_path(deep, "rig.sock") == path  # the same every time: the demo finds what the daemon binds
    other = tmp_path / ("e" * 60) / "cartpole-from-hanging-tuned-lqr"
    assert socket_path(other, "rig.sock") != path  # another deep directory: its own
    with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as s:
        s.bind(str(path))  # it does fit
    path.unlink()
    cfg = load_config(daemon_config(deep, {"transport": "serial", "serial_path": "/dev/null"}, {}))
    assert Path(cfg.daemon.socket) == path
    assert socket_path(tmp_path, "rig.sock") == tmp_path.resolve() / "rig.sock"  # short: where it was


def test_thread_states_read_what_each_thread_of_a_process_is_doing():
    """What the harness prints of a daemon that did not exit: a spinning thread shows R and
    its CPU seconds, a sleeping one S."""
    import subprocess
    import sys
    import time

    from rtctl.harness import thread_states

    code = ("import threading, time\n"
            "threading.Thread(target=time.sleep, args=(30,), name='sleeper').start()\n"
            "while True: pass\n")
    proc = subprocess.Popen([sys.executable, "-c", code])
    try:
        time.sleep(1.0)
        states = thread_states(proc.pid).split("; ")
    finally:
        proc.kill()
        proc.wait()
    assert len(states) == 2
    main, sleeper = states
    assert main.split()[2] == "R" and float(main.split()[-2]) > 0.3
    assert sleeper.split()[2] == "S" and "OTHER" in sleeper
    assert "unreadable" in thread_states(proc.pid)
