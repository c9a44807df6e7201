"""The daemon's own logic in this process, against the minimal responder on python-can's
in-process ``virtual`` bus: the mode table (every command in every mode), a failed
telemetry disk, a lost link, paths checked before the wire, the control socket's
replies, and the status that tells the truth."""

from __future__ import annotations

import errno
import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
import uuid
from pathlib import Path

import can
import numpy as np
import pytest

import firmware_protocol as fp
from rtctl.config import ConfigError, config_from_mapping, load_config
from rtctl.runtime.daemon import Daemon, DaemonRefused
from rtctl.runtime.link import CanLink
from rtctl.runtime.loop import ControlLoop, Mode
from rtctl.runtime.modes import COMMANDS, CommandRefused, allowed_modes
from rtctl.responder import MinimalResponder
from tests.wall_clock import LOGIC_NOT_TIMING


# -- the mode table ----------------------------------------------------------------------------
@pytest.fixture
def rig(tmp_path):
    channel = f"test-{uuid.uuid4().hex}"
    cfg = config_from_mapping({"transport": {"interface": "virtual", "channel": channel},
                               "controller": {"gains": "tuned"}, "loop": {"rate_hz": 500.0, **LOGIC_NOT_TIMING},
                               "telemetry": {"path": str(tmp_path / "runs"), "ring_rows": 4096},
                               "swingup": {"gains": "tuned"}})
    responder = MinimalResponder(can.Bus(interface="virtual", channel=channel))
    link = CanLink(cfg.transport, 0, bus=can.Bus(interface="virtual", channel=channel))
    serving = responder.start_thread()
    loop = ControlLoop(cfg, link)
    loop.handshake()
    yield loop, responder
    responder.stop()
    serving.join(2.0)
    link.close()
    responder.bus.shutdown()


def _into(loop: ControlLoop, responder: MinimalResponder, mode: Mode, hanging: bool = False) -> None:
    """Bring the loop into ``mode`` through the operator's own commands (``hanging``: the
    pendulum down, where ``swingup`` is allowed from ARMED)."""
    # 0.61 rad: never caught; hanging (half a turn of 2048 counts) to swing up from; else a
    # few counts off upright, so the law has something to do
    responder.pend_counts = 1024 if hanging else {Mode.CATCHING: 200, Mode.SWINGING: 1024}.get(mode, 3)
    if mode == Mode.IDLE:
        return
    if mode == Mode.CHECKING:
        loop.command("encoders")
        loop.run(duration_s=0.05)
        return
    loop.command("arm")
    loop.run(duration_s=0.05)
    if mode == Mode.ARMED:
        return
    if mode == Mode.STOPPED:
        loop.command("stop")
        return
    if mode == Mode.FAULT:
        loop.command("estop")
        return
    if mode == Mode.SWINGING:  # the responder's pendulum stays down: the swing goes on
        loop.command("swingup")
        loop.run(duration_s=0.05)
        assert loop.mode == mode
        return
    loop.command("start")
    loop.run(duration_s=0.3, should_stop=lambda: loop.mode == Mode.RUNNING)
    assert loop.mode == mode


def _driver_state_soon(responder, loop) -> fp.DriverState:
    loop.listen(0.05)  # the responder's thread has handled what we sent
    return responder.state


@pytest.mark.parametrize("mode", list(Mode))
@pytest.mark.parametrize("command", sorted(set(COMMANDS) - {"status"}))
def test_every_command_in_every_mode_is_carried_out_or_refused_by_the_table(rig, mode, command):
    loop, responder = rig
    _into(loop, responder, mode, hanging=command == "swingup" and mode == Mode.ARMED)
    arg = {"setpoint": 0.05, "trajectory": loop.reference}.get(command)
    forces_before = len(responder.commands)
    if mode not in allowed_modes(command):
        with pytest.raises(CommandRefused, match=mode.name):
            loop.command(command, arg)
        assert loop.mode == mode  # nothing changed
        if mode in (Mode.ARMED, Mode.CATCHING, Mode.RUNNING, Mode.SWINGING):
            loop.run(duration_s=0.1)
            assert loop.mode == mode and len(responder.commands) > forces_before  # still cycling, supervised
            if mode in (Mode.RUNNING, Mode.SWINGING):
                assert any(f != 0.0 for f in responder.commands[forces_before:])  # the law still acts
        if mode == Mode.CHECKING:
            loop.run(duration_s=0.1)
            assert loop.mode == mode and len(responder.commands) == forces_before  # cycling, never a COMMAND
            assert _driver_state_soon(responder, loop) == fp.DriverState.IDLE
        return
    loop.command(command, arg)
    expected = {"arm": Mode.ARMED, "start": Mode.CATCHING, "swingup": Mode.SWINGING, "stop": Mode.FAULT if mode == Mode.FAULT else Mode.STOPPED,
                "estop": Mode.FAULT, "reset": Mode.IDLE, "encoders": Mode.CHECKING}.get(command, mode)
    assert loop.mode == expected
    state = _driver_state_soon(responder, loop)
    if command in ("stop", "estop"):
        assert state != fp.DriverState.ENABLED  # the motor is off
    if command == "arm":
        assert state == fp.DriverState.ENABLED
    if command == "setpoint":
        assert loop.reference.target == 0.05
    if command == "encoders":
        assert state == fp.DriverState.IDLE
        before = len(responder.commands)  # after the listen: a stop's COMMAND 0 has arrived
        loop.run(duration_s=0.1)
        assert loop.mode == Mode.CHECKING and len(responder.commands) == before  # never a COMMAND
        assert _driver_state_soon(responder, loop) == fp.DriverState.IDLE


def test_arm_while_running_is_refused_and_the_pendulum_stays_balanced(rig):
    """The defect this table fixes: `arm` while RUNNING zeroed the force with the driver
    enabled and no angle window; now it is refused and the law goes on."""
    loop, responder = rig
    _into(loop, responder, Mode.RUNNING)
    with pytest.raises(CommandRefused, match="arm refused: the loop is RUNNING; arm is allowed in IDLE, STOPPED"):
        loop.command("arm")
    loop.run(duration_s=0.2)
    assert loop.mode == Mode.RUNNING and loop.supervisor.fault is None


# -- the daemon around the loop ------------------------------------------------------------------
def _daemon_config(tmp_path: Path, channel: str, **sections) -> object:
    doc = {"transport": {"interface": "virtual", "channel": channel}, "controller": {"gains": "tuned"},
           "loop": {"rate_hz": 500.0, **LOGIC_NOT_TIMING},
           "telemetry": {"path": str(tmp_path / "runs"), "ring_rows": 4096},
           "daemon": {"socket": str(tmp_path / "ctl" / "rtctl.sock")}}
    for key, table in sections.items():
        doc[key] = {**doc.get(key, {}), **table}
    return config_from_mapping(doc)


@pytest.fixture
def bus_channel():
    channel = f"test-{uuid.uuid4().hex}"
    responder = MinimalResponder(can.Bus(interface="virtual", channel=channel))
    serving = responder.start_thread()
    yield channel, responder
    responder.stop()
    serving.join(2.0)
    responder.bus.shutdown()


def _virtual_link(channel: str):
    return lambda transport, node: CanLink(transport, node, bus=can.Bus(interface="virtual", channel=channel))


@pytest.mark.heavy
def test_a_telemetry_write_error_trips_within_two_cycles_and_shutdown_still_completes(tmp_path, bus_channel,
                                                                                    monkeypatch):
    channel, responder = bus_channel
    cfg = _daemon_config(tmp_path, channel)
    lines: list[str] = []
    daemon = Daemon(cfg, link_factory=_virtual_link(channel), say=lines.append)
    from rtctl.runtime import telemetry

    real_drain = telemetry.TelemetryWriter._drain
    failed_at: list[int] = []

    def drain(writer):
        if daemon.loop is not None and daemon.loop.k > 300:
            failed_at.append(daemon.loop.k)
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        real_drain(writer)

    monkeypatch.setattr(telemetry.TelemetryWriter, "_drain", drain)
    summary = daemon.serve(autostart=True, duration_s=5.0, with_socket=True)
    assert summary["fault"] is not None and "No space left on device" in summary["fault"]["reason"]
    assert summary["fault"]["reason"].startswith("telemetry: ")  # named by its part
    assert summary["fault"]["cycle"] - failed_at[0] <= 2  # the safe stop came within two cycles
    assert summary["mode"] == "FAULT" and responder.state != fp.DriverState.ENABLED
    assert any("telemetry" in p for p in summary["problems"])
    assert not Path(cfg.daemon.socket).exists()  # the socket is gone
    assert (Path(summary["run_dir"]) / "summary.json").exists()  # the summary was written


def _once_cycling(daemon: Daemon, action) -> tuple[threading.Thread, list[int]]:
    """A started thread that runs ``action`` once the daemon's loop is past cycle 200 with its
    run directory and socket made; the list gets the cycle it ran at."""
    at: list[int] = []

    def wait_then_act() -> None:
        deadline = time.monotonic() + 5.0
        while time.monotonic() < deadline and not (daemon.loop is not None and daemon.loop.k > 200
                                                   and daemon.run_dir is not None
                                                   and Path(daemon.cfg.daemon.socket).exists()):
            time.sleep(0.01)
        at.append(daemon.loop.k)
        action()

    thread = threading.Thread(target=wait_then_act)
    thread.start()
    return thread, at


@pytest.mark.heavy
@pytest.mark.parametrize("replace", [False, True])
def test_a_removed_or_replaced_control_socket_trips_the_rig(tmp_path, bus_channel, replace):
    """The socket file deleted (or another put in its place) while the loop drives the motor:
    ctl, and so the operator's stop, cannot reach the daemon any more. That is a trip with
    its reason; the file put in its place is not removed at shutdown."""
    channel, responder = bus_channel
    cfg = _daemon_config(tmp_path, channel)
    daemon = Daemon(cfg, link_factory=_virtual_link(channel), say=lambda text: None)
    path = Path(cfg.daemon.socket)

    def remove() -> None:
        path.unlink()
        if replace:
            other = socket.socket(socket.AF_UNIX)
            other.bind(str(path))
            other.close()

    helper, removed_at = _once_cycling(daemon, remove)
    summary = daemon.serve(autostart=True, duration_s=4.0, with_socket=True)
    helper.join()
    reason = summary["fault"]["reason"]
    assert reason.startswith("the control socket") and "removed or replaced" in reason, summary["fault"]
    # checked every 0.5 s: the trip comes well before the run's end (500 Hz: 2000 cycles)
    assert summary["fault"]["cycle"] - removed_at[0] < 400
    assert responder.state != fp.DriverState.ENABLED
    assert path.exists() == replace  # someone else's file stays


@pytest.mark.heavy
def test_a_removed_run_directory_trips_the_rig(tmp_path, bus_channel):
    """The run's telemetry directory deleted while the motor is driven: the rows would go to
    a file no longer on disk, lost unseen until the stop's export failed. A trip instead."""
    import shutil

    channel, responder = bus_channel
    cfg = _daemon_config(tmp_path, channel)
    daemon = Daemon(cfg, link_factory=_virtual_link(channel), say=lambda text: None)
    helper, removed_at = _once_cycling(daemon, lambda: shutil.rmtree(daemon.run_dir))
    summary = daemon.serve(autostart=True, duration_s=3.0, with_socket=True)
    helper.join()
    reason = summary["fault"]["reason"]
    assert reason.startswith("telemetry: cannot write") and "removed while being written" in reason, reason
    assert summary["fault"]["cycle"] - removed_at[0] < 100  # the writer looks every 50 ms
    assert responder.state != fp.DriverState.ENABLED


@pytest.mark.heavy
def test_a_full_disk_trips_the_rig(tmp_path, bus_channel):
    """A real ENOSPC: telemetry on a 64 KiB tmpfs (root can mount one; skipped otherwise)."""
    mount = tmp_path / "small"
    mount.mkdir()
    done = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=64k", "tmpfs", str(mount)], capture_output=True)
    if done.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {done.stderr.decode().strip()}")
    try:
        channel, responder = bus_channel
        cfg = _daemon_config(tmp_path, channel, telemetry={"path": str(mount / "runs")})
        daemon = Daemon(cfg, link_factory=_virtual_link(channel), say=lambda text: None)
        summary = daemon.serve(autostart=True, duration_s=6.0, with_socket=True)
        assert "No space left on device" in summary["fault"]["reason"], summary["fault"]
        assert summary["fault"]["cycle"] < 1000  # at the full disk (~180 kB of rows a second), not at the end
        assert responder.state != fp.DriverState.ENABLED
        assert not Path(cfg.daemon.socket).exists()
    finally:
        subprocess.run(["umount", str(mount)], capture_output=True)


def test_a_lost_link_is_a_trip_with_its_reason(tmp_path):
    """The pty's other side closes while the loop balances: a trip naming the link, and
    the daemon's batch run ends instead of spinning on a dead descriptor."""
    import tty

    import serial

    from rtctl.runtime.link import SerialLink

    master, slave = os.openpty()
    tty.setraw(master)
    tty.setraw(slave)
    cfg = config_from_mapping({"transport": {"kind": "serial", "interface": "serial", "device": os.ttyname(slave)},
                               "controller": {"gains": "tuned"}, "loop": {"rate_hz": 500.0, **LOGIC_NOT_TIMING},
                               "telemetry": {"path": str(tmp_path / "runs")},
                               "daemon": {"socket": str(tmp_path / "rtctl.sock")}})
    responder = MinimalResponder(fd=master)
    serving = responder.start_thread()
    link = SerialLink(cfg.transport, 0, port=serial.Serial(os.ttyname(slave), 1_000_000, timeout=0))
    os.close(slave)
    daemon = Daemon(cfg, link_factory=lambda transport, node: link, say=lambda text: None)
    closer = threading.Timer(0.8, lambda: (responder.stop(), serving.join(), os.close(master)))
    closer.start()
    summary = daemon.serve(autostart=True, duration_s=10.0, with_socket=False)
    closer.join()
    assert summary["fault"] is not None and "driver link lost" in summary["fault"]["reason"]
    assert any("link was lost" in p for p in summary["problems"])


# -- before the wire ------------------------------------------------------------------------------
def test_a_second_daemon_on_the_same_config_is_refused_before_it_opens_the_link(tmp_path, bus_channel):
    channel, _ = bus_channel
    cfg = _daemon_config(tmp_path, channel)
    first = Daemon(cfg, link_factory=_virtual_link(channel), say=lambda text: None)
    first._prepare_offline(with_socket=True)
    opened = []
    second = Daemon(cfg, link_factory=lambda *a: opened.append(a), say=lambda text: None)
    try:
        with pytest.raises(DaemonRefused, match="another daemon"):
            second.serve(autostart=True, with_socket=True)
        assert not opened  # nothing was opened, nothing reached the wire
    finally:
        first.shutdown()


@pytest.mark.parametrize("which", ["telemetry writer", "control socket"])
def test_sigterm_while_a_helper_thread_starts_ends_start_up_cleanly_with_the_thread_whole(
        tmp_path, bus_channel, monkeypatch, which):
    """The CI failure of 2026-12-18, made deterministic: SIGTERM just after the daemon's
    helper thread was launched, inside Thread.start. Start-up ends, the link is never
    opened, and the helper does not die with a traceback beside it."""
    from rtctl.runtime.daemon_signals import StopSignals

    channel, _ = bus_channel
    cfg = _daemon_config(tmp_path, channel)
    unraisable = []
    monkeypatch.setattr(sys, "unraisablehook", lambda info: unraisable.append(info.exc_value))
    launch = threading._start_new_thread
    launches = []
    target = ["telemetry writer", "control socket"].index(which)

    def launch_and_maybe_signal(*args, **kwargs):
        ident = launch(*args, **kwargs)
        launches.append(ident)
        if len(launches) == target + 1:
            os.kill(os.getpid(), signal.SIGTERM)
        return ident

    monkeypatch.setattr(threading, "_start_new_thread", launch_and_maybe_signal)
    opened = []
    lines: list[str] = []
    signals = StopSignals().install()
    try:
        daemon = Daemon(cfg, signals=signals, link_factory=lambda *a: opened.append(a), say=lines.append)
        summary = daemon.serve(autostart=True, with_socket=True)
    finally:
        signals.restore()
    time.sleep(0.2)  # an orphaned thread's KeyError comes at its own start
    assert not opened
    assert any("SIGTERM during start-up" in line for line in lines), lines
    assert unraisable == []
    assert summary["problems"] == []


@pytest.mark.parametrize(("section", "value", "words"), [
    ("telemetry", {"path": "/proc/version/runs"}, "telemetry.path"),
    ("daemon", {"trajectory_dir": "/nonexistent-dir"}, "daemon.trajectory_dir"),
])
def test_unusable_paths_are_found_before_the_wire(tmp_path, bus_channel, section, value, words):
    channel, _ = bus_channel
    cfg = _daemon_config(tmp_path, channel, **{section: value})
    opened = []
    daemon = Daemon(cfg, link_factory=lambda *a: opened.append(a), say=lambda text: None)
    with pytest.raises(ConfigError, match=words):
        daemon.serve(autostart=True)
    assert not opened


def test_a_regular_file_at_the_socket_path_is_refused_not_removed(tmp_path, bus_channel):
    channel, _ = bus_channel
    cfg = _daemon_config(tmp_path, channel)
    path = Path(cfg.daemon.socket)
    path.parent.mkdir(parents=True)
    path.write_text("precious")
    daemon = Daemon(cfg, link_factory=lambda *a: None, say=lambda text: None)
    with pytest.raises(ConfigError, match="daemon.socket: .* is not a socket"):
        daemon.serve()
    assert path.read_text() == "precious"


def test_socket_directories_that_cannot_be_made_are_one_line_exit_2(tmp_path):
    """A file where the socket's directory should be, and a user who may not write /run:
    one line naming the path and what to do, exit 2, no traceback."""
    import sys

    blocker = tmp_path / "blocker"
    blocker.write_text("")
    config = tmp_path / "rig.toml"
    config.write_text(f'[transport]\ninterface = "virtual"\n[daemon]\nsocket = "{blocker}/rtctl.sock"\n'
                      f'[telemetry]\npath = "{tmp_path}/runs"\n')
    out = subprocess.run([sys.executable, "-m", "rtctl.cli", "daemon", "--config", str(config)], capture_output=True,
                         text=True, timeout=120)
    assert out.returncode == 2 and "Traceback" not in out.stderr
    assert f"cannot create the socket directory {blocker}: a file of that name is in the way" in out.stderr
    from rtctl.runtime import control_socket

    # a user who may not write /run (root may write anything: the refusal is simulated)
    cfg = config_from_mapping({"transport": {"interface": "virtual"}, "telemetry": {"path": str(tmp_path / "runs")}})
    real_access = os.access
    try:
        control_socket.os.access = lambda path, mode: False if str(path).startswith("/run") else real_access(path, mode)
        with pytest.raises(ConfigError, match=r"daemon.socket: cannot create the socket in /run/rtctl: permission "
                                              r"denied \(set daemon.socket to a path you can write\)"):
            Daemon(cfg, link_factory=lambda *a: None, say=lambda text: None).serve()
    finally:
        control_socket.os.access = real_access


def test_config_file_errors_name_the_file_and_the_problem(tmp_path):
    with pytest.raises(ConfigError, match="is a directory"):
        load_config(tmp_path)
    bad = tmp_path / "latin1.toml"
    bad.write_bytes(b'[rig]\nplant = "cartp\xf6le"\n')
    with pytest.raises(ConfigError, match="not UTF-8"):
        load_config(bad)
    with pytest.raises(ConfigError, match="CPU 64 does not exist"):
        config_from_mapping({"realtime": {"cpu_affinity": [64]}})
    with pytest.raises(ConfigError, match="unknown key transport.allow_host_multicast"):
        config_from_mapping({"transport": {"allow_host_multicast": True}})


def test_relative_paths_resolve_against_the_config_files_directory(tmp_path, monkeypatch):
    where = tmp_path / "etc"
    where.mkdir()
    (where / "rig.toml").write_text('[telemetry]\npath = "runs"\n[controller]\ngains = "mine.toml"\n'
                                    '[daemon]\nsocket = "ctl.sock"\n')
    monkeypatch.chdir(tmp_path)
    cfg = load_config(where / "rig.toml")
    assert cfg.telemetry.path == str(where / "runs") and cfg.controller.gains == str(where / "mine.toml")
    assert cfg.daemon.socket == str(where / "ctl.sock") and cfg.daemon.trajectory_dir == str(where)
    assert load_config(where / "rig.toml").controller.gains != "tuned"
    (where / "named.toml").write_text('[controller]\ngains = "tuned-lqr"\n')
    assert load_config(where / "named.toml").controller.gains == "tuned-lqr"


# -- the control socket ----------------------------------------------------------------------------
def _serving(daemon: Daemon) -> tuple[threading.Thread, str]:
    """The daemon serving in a thread, once its socket answers."""
    runner = threading.Thread(target=lambda: daemon.serve(with_socket=True))
    runner.start()
    sock = daemon.cfg.daemon.socket
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline:
        if os.path.exists(sock) and daemon.loop is not None and daemon.link is not None:
            try:
                if _request(sock, b'{"cmd": "status"}\n')[0].get("ok"):
                    return runner, sock
            except OSError:
                pass
        time.sleep(0.02)
    raise AssertionError("the daemon's socket did not answer within 30 s")


def _request(path: str, payload: bytes) -> list[dict]:
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
        s.settimeout(5.0)
        s.connect(path)
        s.sendall(payload)
        data = b""
        while data.count(b"\n") < payload.count(b"\n"):
            chunk = s.recv(65536)
            if not chunk:
                break
            data += chunk
    return [json.loads(line) for line in data.splitlines()]


def test_the_control_socket_answers_every_request_and_status_tells_the_truth(tmp_path, bus_channel):
    channel, responder = bus_channel
    cfg = _daemon_config(tmp_path, channel, daemon={"trajectory_dir": str(tmp_path)})
    (tmp_path / "square.toml").write_text('[reference]\nkind = "square"\namplitude = 0.05\n')
    daemon = Daemon(cfg, link_factory=_virtual_link(channel), say=lambda text: None)
    runner, sock = _serving(daemon)
    try:
        replies = _request(sock, b'[1, 2]\nnull\n{"cmd": "fly"}\n{"cmd": "setpoint", "arg": "up"}\n'
                                 b'{"cmd": "trajectory", "arg": null}\n{"cmd": "trajectory", "arg": "/etc/passwd"}\n'
                                 b'{"cmd": "status"}\n')
        assert [r["ok"] for r in replies] == [False] * 6 + [True]
        assert "JSON object" in replies[0]["error"] and "JSON object" in replies[1]["error"]
        assert "unknown command 'fly'" in replies[2]["error"]
        assert "needs a number" in replies[3]["error"]
        assert "needs a file path" in replies[4]["error"] and "must be in" in replies[5]["error"]
        state = replies[6]
        assert state["mode"] == "IDLE" and state["driver"]["state"] in ("IDLE", "unknown")
        assert _request(sock, b'{"cmd": "trajectory", "arg": "square.toml"}\n')[0]["ok"]
        assert _request(sock, b'{"cmd": "arm"}\n')[0]["ok"]
        assert _request(sock, b'{"cmd": "arm"}\n')[0]["error"].startswith("arm refused: the loop is ARMED")
        responder.state = fp.DriverState.FAULT  # the driver faults on its own: the loop trips
        deadline = time.monotonic() + 5
        while (s := _request(sock, b'{"cmd": "status"}\n')[0])["mode"] != "FAULT" and time.monotonic() < deadline:
            time.sleep(0.05)
        assert s["mode"] == "FAULT" and "driver fault" in s["fault"]["reason"]
        assert s["faults"][-1]["reason"] == s["fault"]["reason"]
        assert s["driver"]["state"] == "FAULT" and s["driver"]["state_age_s"] is not None  # not ENABLED
    finally:
        daemon.stop_requested.set()
        runner.join(30)
    assert not os.path.exists(sock)


def test_status_says_where_the_pendulum_is_and_what_the_catch_waits_for(tmp_path, bus_channel):
    """A pendulum that fell before `ctl start` is never caught: the status shows the angle
    the encoders read beside the catch window, not only the mode."""
    import math
    import sys

    channel, responder = bus_channel
    responder.pend_counts = 200  # 200 of 2048 counts per revolution: 0.61 rad, outside the 0.12 rad window
    cfg = _daemon_config(tmp_path, channel)
    daemon = Daemon(cfg, link_factory=_virtual_link(channel), say=lambda text: None)
    runner, sock = _serving(daemon)
    try:
        idle = _request(sock, b'{"cmd": "status"}\n')[0]
        assert idle["mode"] == "IDLE" and idle["state"] is None  # no SENSOR yet: nothing to show
        assert _request(sock, b'{"cmd": "arm"}\n')[0]["ok"]
        assert _request(sock, b'{"cmd": "start"}\n')[0]["ok"]
        deadline = time.monotonic() + 5
        while (s := _request(sock, b'{"cmd": "status"}\n')[0])["cycle"] < 100 and time.monotonic() < deadline:
            time.sleep(0.05)
        assert s["mode"] == "CATCHING"
        assert s["state"]["theta"]["value"] == pytest.approx(200 * 2 * math.pi / 2048, abs=1e-3)
        assert s["state"]["theta"]["unit"] == "rad" and s["state"]["x_dot"]["unit"] == "m/s"
        assert s["catch_window"] == {"coordinate": "theta", "angle_rad": cfg.safety.catch_angle_rad,
                                     "rate_rad_s": cfg.safety.catch_rate_rad_s,
                                     "timeout_s": cfg.safety.catch_timeout_s}
        out = subprocess.run([sys.executable, "-m", "rtctl.cli", "ctl", "--socket", sock, "status"],
                             capture_output=True, text=True, timeout=60)
        assert out.returncode == 0, out.stderr
        assert "theta = +0.6136 rad" in out.stdout
        assert f"catching     waits for |theta| < {cfg.safety.catch_angle_rad:g} rad" in out.stdout
    finally:
        daemon.stop_requested.set()
        runner.join(30)


def test_the_ready_event_says_when_the_commands_step_over_a_motor_dead_zone(tmp_path, bus_channel):
    """An operator reading the events sees that the COMMANDs are not the law's forces."""
    channel, _ = bus_channel
    for deadband, said in ((0.0, None), (0.05, "COMMANDs step over a 0.05 N motor dead zone")):
        cfg = _daemon_config(tmp_path / str(deadband), channel, controller={"deadband_n": deadband})
        daemon = Daemon(cfg, link_factory=_virtual_link(channel), say=lambda text: None)
        runner, sock = _serving(daemon)
        try:
            # the socket answers from before the handshake; the ready event follows it
            deadline = time.monotonic() + 30
            while True:
                ready = [e for e in _request(sock, b'{"cmd": "status"}\n')[0]["events"] if " ready: " in e]
                if ready or time.monotonic() > deadline:
                    break
                time.sleep(0.02)
            assert len(ready) == 1
            assert ("dead zone" in ready[0]) == (said is not None)
            assert said is None or said in ready[0]
        finally:
            daemon.stop_requested.set()
            runner.join(30)


def test_every_run_gets_its_own_telemetry_directory_and_latest_points_at_the_newest(tmp_path, bus_channel):
    channel, _ = bus_channel
    cfg = _daemon_config(tmp_path, channel)
    dirs = []
    for _ in range(2):
        daemon = Daemon(cfg, link_factory=_virtual_link(channel), say=lambda text: None)
        summary = daemon.serve(autostart=True, duration_s=0.3, with_socket=False)
        dirs.append(Path(summary["run_dir"]))
    assert dirs[0] != dirs[1] and all((d / "telemetry.npz").is_file() for d in dirs)
    assert (tmp_path / "runs" / "latest").resolve() == dirs[1].resolve()
    meta = json.loads((dirs[1] / "telemetry.json").read_text())
    assert meta["events"] and meta["events"][0]["text"].startswith("telemetry:") and "fault" in meta


def test_ctl_refusals_exit_1_with_the_reason_on_stderr_and_the_reply_as_json(tmp_path, bus_channel):
    import sys

    channel, _ = bus_channel
    cfg = _daemon_config(tmp_path, channel)
    daemon = Daemon(cfg, link_factory=_virtual_link(channel), say=lambda text: None)
    runner, sock = _serving(daemon)
    try:
        ctl = [sys.executable, "-m", "rtctl.cli", "ctl", "--socket", sock]
        out = subprocess.run([*ctl, "setpoint", "x=5"], capture_output=True, text=True, timeout=60)
        assert out.returncode == 1 and out.stdout == ""
        assert out.stderr.startswith("rtctl: refused: set point x = 5.0 m is outside the soft limits")
        out = subprocess.run([*ctl, "start", "--json"], capture_output=True, text=True, timeout=60)
        assert out.returncode == 1 and "start refused: the loop is IDLE" in out.stderr
        assert json.loads(out.stdout)["ok"] is False
        out = subprocess.run([*ctl, "status"], capture_output=True, text=True, timeout=60)
        assert out.returncode == 0 and out.stdout.startswith("mode         IDLE")
    finally:
        daemon.stop_requested.set()
        runner.join(30)


def test_help_config_describes_every_key_with_its_unit_and_modes_in_octal():
    from rtctl.config import config_keys, describe_defaults

    text = describe_defaults()
    blocks = {block.lstrip("[").split("]")[0]: block for block in text.split("\n[")}
    keys = list(config_keys())
    assert len(keys) > 50
    for section, key, _default, info in keys:
        line = next(line for line in blocks[section].splitlines() if line.strip().startswith(f"{key} ="))
        assert info.description, f"{section}.{key} has no description"
        assert info.description in line
    assert "socket_mode = 0o660" in text and "432" not in text
    assert "rate_hz = 1000.0 [Hz]" in text


@pytest.mark.parametrize("flag", ["--help", "--help-config"])
def test_daemon_help_prints_and_exits_without_starting_anything(flag):
    out = subprocess.run([sys.executable, "-m", "rtctl.cli", "daemon", flag], capture_output=True, text=True,
                         timeout=120)
    assert out.returncode == 0 and out.stdout.strip()
    assert "starting (pid" not in out.stderr  # no signal handlers, no start-up: it only prints


@pytest.mark.parametrize("running_rows", [1, 2])
def test_the_summary_of_a_run_stopped_just_after_the_catch_prints(running_rows):
    """SIGTERM a cycle after the catch: one or two RUNNING rows, no steady half to measure.
    The summary says "-" for those figures (it raised a TypeError at the end of the run)."""
    from rtctl.commands.daemon import format_run as _format_run
    from rtctl.runtime.daemon import performance

    n = 5
    mode = np.array([int(Mode.CATCHING)] * (n - running_rows) + [int(Mode.RUNNING)] * running_rows)
    log = {"mode": mode, "overrun": np.zeros(n), "skipped": np.zeros(n), "sensor_ok": np.ones(n),
           "lateness_us": np.full(n, 3.0), "est_theta": np.full(n, 0.02), "force_cmd": np.full(n, 0.5),
           "cycle": np.arange(n, dtype=float)}
    perf = performance(log, 1000.0)
    text = _format_run({"mode": "STOPPED", "counters": {}, "performance": perf})
    assert "balanced" in text and "steady RMS theta" in text
    if running_rows == 1:
        assert "steady RMS theta - rad; steady force RMS - N" in text
