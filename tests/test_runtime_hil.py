"""The runtime against the HIL rig in its own process, on the wall clock (``realtime``).

Real processes on real transports: the rig (``python -m hil``) on a pty or on python-can's
udp_multicast inside a private network namespace, the daemon (``rtctl daemon``) on the
other side, judged from the rig's ground truth and the daemon's telemetry. Every wait is
for readiness (the rig's ready file, the daemon's READY=1, a status the daemon reports),
never a fixed sleep. Timing is never asserted. The control logic itself is judged on the
lockstep bench (tests/test_bench_lockstep.py), which the machine's load cannot disturb.
"""

from __future__ import annotations

import functools
import json
import os
import random
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from rtctl.runtime.ctl import send_command
from rtctl.harness import DaemonProcess, RigProcess, daemon_config
from rtctl.placement import machine_plan
from rtctl.runtime.telemetry import load
from tests.rig_runs import (batch_run, daemon_sections, motor_driven_after, rig_doc, shipped_examples, since_release,
                            start_rig)

pytestmark = pytest.mark.realtime
REPO = Path(__file__).resolve().parent.parent
RTCTL = [sys.executable, "-m", "rtctl.cli"]


def retried(times: int = 3):
    """Run a rig test up to ``times`` times, each in a fresh directory; pass on the first success.

    This VM stalls for tens to hundreds of milliseconds now and then (host steal,
    ../shared/MEASURED.md). A stall longer than the driver's watchdog stops the rig,
    correctly, and says nothing about the controller. Every failed attempt is printed,
    and the test fails if no attempt passes.
    """
    def wrap(test):
        @functools.wraps(test)
        def run(tmp_path, *args, **kwargs):
            failures = []
            for attempt in range(times):
                where = tmp_path / f"attempt{attempt}"
                where.mkdir()
                try:
                    return test(where, *args, **kwargs)
                except AssertionError as exc:
                    failures.append(f"attempt {attempt + 1}: {str(exc)[:600]}")
                    print(f"{test.__name__}: {failures[-1]}")
            raise AssertionError("every attempt failed:\n" + "\n".join(failures))
        return run
    return wrap


def wait_for(predicate, timeout_s: float, what: str):
    """Poll ``predicate()`` until it returns something true; its value."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(0.05)
    raise AssertionError(f"{what} not within {timeout_s:g} s")


def status(sock: str) -> dict:
    return send_command(sock, "status")


def ctl(config: Path, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run([*RTCTL, "ctl", "--config", str(config), *args], capture_output=True, text=True, timeout=30)


def cycling_for(sock: str, cycles: int, timeout_s: float = 60.0) -> dict:
    return wait_for(lambda: (s := status(sock))["cycle"] >= cycles and s, timeout_s, f"{cycles} cycles")


def caught_and_balancing(sock: str, within_s: float, cycles: int = 5000) -> dict:
    """Wait for the catch (RUNNING, or a FAULT that fails the test), then ``cycles`` more of
    RUNNING without a fault; the status then."""
    caught = wait_for(lambda: (s := status(sock))["mode"] in ("RUNNING", "FAULT") and s, within_s, "the catch")
    assert caught["mode"] == "RUNNING", caught
    running = cycling_for(sock, caught["cycle"] + cycles)
    assert running["mode"] == "RUNNING" and running["fault"] is None, running
    return running


def start_daemon(tmp_path: Path, info: dict, sections: dict, *args: str) -> tuple[DaemonProcess, Path, str]:
    config = daemon_config(tmp_path, info, sections)
    daemon = DaemonProcess(tmp_path, config, *args, netns_pid=info.get("netns_pid"))
    daemon.wait_ready()
    return daemon, config, str(tmp_path / "rig.sock")


# -- the shipped examples, by hand ------------------------------------------------------------
SHIPPED_EXAMPLES = {  # transport: (the HIL rig's example, the daemon's)
    "serial": ("hil/examples/cartpole-serial.toml", "rtctl/examples/rig-cartpole-serial.toml"),
    "udp_multicast": ("hil/examples/cartpole-udp.toml", "rtctl/examples/rig-cartpole.toml"),
}


@pytest.mark.parametrize("transport", sorted(SHIPPED_EXAMPLES))
@retried()
def test_the_shipped_example_started_by_hand_catches_and_balances(tmp_path, transport):
    """As docs/rig-bring-up.md and the examples' headers say: the rig on its CPU, the daemon
    on its own (on CAN in the rig's network namespace), `ctl arm`, a pause, `ctl start`.
    Only the machine-local paths of the shipped files are moved into the test's directory;
    every other setting is as shipped. (The CAN example once let the pendulum fall before
    the daemon was up: the catch never came.)"""
    if transport == "udp_multicast" and os.geteuid() != 0:
        pytest.skip("udp_multicast needs a private network namespace, which needs root")
    hil_doc, rig_cfg, config = shipped_examples(tmp_path, *SHIPPED_EXAMPLES[transport])
    rig = RigProcess(tmp_path, hil_doc, duration_s=120, preexec=machine_plan().rig_preexec())
    try:
        info = rig.wait_ready()
        daemon = DaemonProcess(tmp_path, config, netns_pid=info.get("netns_pid"))
        daemon.wait_ready()
        assert ctl(config, "arm").returncode == 0
        time.sleep(1.0)  # at human speed: the hand still holds the pendulum
        started = ctl(config, "start")
        assert started.returncode == 0, started.stderr
        caught_and_balancing(rig_cfg["daemon"]["socket"], 10.0)
        daemon.signal()
        rc, stdout, stderr = daemon.wait()
    finally:
        rig.stop()
    assert rc == 0, stderr[-2000:]
    truth, _ = rig.truth()
    assert np.isfinite(truth["release_t"])  # the hand let go when the controller pushed
    t = since_release(truth)
    last = (t > 4.0) & (t < 5.0)
    assert last.any() and float(np.max(np.abs(truth["sync_x"][last, 1]))) < 0.02


# -- stopping ----------------------------------------------------------------------------------
@pytest.mark.parametrize(("transport", "signum"), [("serial", signal.SIGTERM), ("udp_multicast", signal.SIGTERM),
                                                   ("serial", signal.SIGHUP), ("serial", signal.SIGQUIT)],
                         ids=lambda v: getattr(v, "name", v))
@retried()
def test_a_stop_signal_stops_safely_with_every_cycle_logged(tmp_path, transport, signum):
    """SIGTERM as systemd sends it, SIGHUP as a closing terminal does, SIGQUIT as ^\\ does:
    each is the safe stop (the in-process test covers every signal in every mode)."""
    if transport == "udp_multicast" and os.geteuid() != 0:
        pytest.skip("udp_multicast needs a private network namespace, which needs root")
    rig = start_rig(tmp_path, rig_doc(initial={"theta": 0.02}, transport=transport), 120,
                    netns=transport == "udp_multicast")
    try:
        info = rig.wait_ready()
        daemon, _, sock = start_daemon(tmp_path, info, daemon_sections(), "--autostart", "--json")
        cycling_for(sock, 1500)
        daemon.signal(signum)
        rc, stdout, stderr = daemon.wait()
    finally:
        rig.stop()
    assert rc == 0, stdout[-2000:] + stderr[-2000:]
    summary = json.loads(stdout)  # the JSON alone: events went to stderr
    assert summary["mode"] == "STOPPED" and summary["stopped_by"] == signum.name
    log = load(summary["files"]["npz"])
    cycles = log["cycle"]
    assert len(cycles) == summary["counters"]["cycles"] > 1000
    assert np.array_equal(cycles, np.arange(len(cycles)))  # no gap up to the stop
    truth, _ = rig.truth()
    reasons = list(truth["transition_reason"])
    assert "enable" in reasons
    # The motor is off soon after the last COMMAND: normally by the daemon's DISABLE,
    # at worst by the driver's watchdog (60 ms here).
    last_command = float(truth["cmd_t"][truth["cmd_fresh"] > 0].max())
    off = [float(t) for t, r in zip(truth["transition_t"], reasons) if r in ("disable", "watchdog expired")]
    assert off and off[0] - last_command <= 0.060 + 1e-3, (reasons, last_command, off)
    print(f"{signum.name} over {transport}: motor off {1000 * (off[0] - last_command):.2f} ms after the last COMMAND "
          f"({'DISABLE' if 'disable' in reasons else 'watchdog'})")


@retried()
def test_usr1_and_usr2_leave_a_balancing_daemon_balancing(tmp_path):
    rig = start_rig(tmp_path, rig_doc(initial={"theta": 0.02}), 120)
    try:
        info = rig.wait_ready()
        daemon, _, sock = start_daemon(tmp_path, info, daemon_sections(), "--autostart", "--json")
        running = wait_for(lambda: (s := status(sock))["mode"] == "RUNNING" and s["cycle"] > 1000 and s, 30.0,
                           "balancing")
        daemon.signal(signal.SIGUSR1)
        daemon.signal(signal.SIGUSR2)
        later = cycling_for(sock, running["cycle"] + 1000)
        assert later["mode"] == "RUNNING" and later["fault"] is None, later
        assert any("SIGUSR1 ignored" in e for e in later["events"]), later["events"]
        daemon.signal(signal.SIGTERM)
        rc, stdout, stderr = daemon.wait()
    finally:
        rig.stop()
    assert rc == 0 and json.loads(stdout)["stopped_by"] == "SIGTERM", stderr[-2000:]


SPIN_THEN_SLEEP = "import time\nend = time.monotonic() + 0.3\nwhile time.monotonic() < end: pass\ntime.sleep(30)"


def _on_cpu_at_fifo(cpu: int, priority: int):
    def place() -> None:
        os.sched_setaffinity(0, {cpu})
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    return place


@retried()
def test_a_real_time_task_that_stalls_the_loop_is_named_in_the_verdict(tmp_path):
    """Another process's SCHED_FIFO loop at the loop's priority spins 300 ms on the loop's
    CPU (a second rig's daemon placed alike): the driver's 60 ms watchdog stops the motor,
    and the daemon says why, naming the pid, instead of only "driver fault: WATCHDOG"."""
    plan = machine_plan()
    if not plan.realtime:
        pytest.skip("needs SCHED_FIFO rights (a loop at FIFO 80 that another task can stall)")
    cpu = plan.loop_cpus[-1]
    rig = start_rig(tmp_path, rig_doc(initial={"theta": 0.02}), 120)
    spinner = None
    try:
        info = rig.wait_ready()
        daemon, _, sock = start_daemon(tmp_path, info, daemon_sections(), "--autostart", "--json")
        wait_for(lambda: (s := status(sock))["mode"] == "RUNNING" and s["cycle"] > 1000, 30.0, "balancing")
        spinner = subprocess.Popen([sys.executable, "-c", SPIN_THEN_SLEEP], preexec_fn=_on_cpu_at_fifo(cpu, 80))
        tripped = wait_for(lambda: (s := status(sock))["mode"] == "FAULT" and s, 30.0, "the trip")
        daemon.signal(signal.SIGTERM)
        rc, stdout, stderr = daemon.wait()
    finally:
        if spinner is not None:
            spinner.kill()
            spinner.wait()
        rig.stop()
    stall = tripped["stall"]
    assert stall["loop_ms"] > 60.0, stall
    assert f"another real-time task ran on CPU {cpu}, pid {spinner.pid}" in stall["text"], stall
    summary = json.loads(stdout)
    assert summary["stall"]["text"] == stall["text"]  # the verdict of the moment, not of the exit
    print(f"verdict: {tripped['fault']['reason']}; {stall['text']}")


@retried()
def test_after_a_driver_reboot_reset_and_arm_recover_without_restarting_the_daemon(tmp_path):
    """The lab's CAN rig restarted on the bus: `ctl reset` then `ctl arm` answered "ok: ARMED"
    while the driver stayed IDLE, and `start` tripped "driver left ENABLED". Now the trip
    names the reboot, the daemon introduces the driver again by itself, and reset + arm
    enable the rebooted driver for real (its ground truth shows the ENABLE)."""
    rig = start_rig(tmp_path, rig_doc(initial={"theta": 0.02}, faults={"driver_reboot_at_s": [12.0]}), 120)
    try:
        info = rig.wait_ready()
        daemon, config, sock = start_daemon(tmp_path, info, daemon_sections(), "--autostart")
        tripped = wait_for(lambda: (s := status(sock))["mode"] == "FAULT" and s, 40.0, "the trip")
        assert tripped["fault"]["reason"].startswith("driver rebooted ("), tripped["fault"]
        wait_for(lambda: status(sock)["driver"]["reintroduce"] is None, 10.0, "the driver introduced again")
        assert ctl(config, "reset").returncode == 0
        armed = ctl(config, "arm")
        assert armed.returncode == 0, armed.stderr
        state = wait_for(lambda: (s := status(sock))["driver"]["state"] == "ENABLED" and s, 5.0, "ENABLED")
        assert state["mode"] == "ARMED" and state["fault"] is None, state
        cycling_for(sock, state["cycle"] + 500)  # cycling, supervised, the driver enabled
        assert status(sock)["mode"] == "ARMED"
        daemon.signal(signal.SIGTERM)
        rc, _, stderr = daemon.wait()
    finally:
        rig.stop()
    assert rc == 0, stderr[-2000:]
    truth, _ = rig.truth()
    reasons = [str(r) for r in truth["transition_reason"]]
    assert "reboot" in reasons and "enable" in reasons[reasons.index("reboot"):], reasons


@retried()
def test_sigkill_leaves_the_watchdog_to_stop_the_motor(tmp_path):
    rig = start_rig(tmp_path, rig_doc(initial={"theta": 0.02}, output={"record_steps": True}), 120)
    try:
        info = rig.wait_ready()
        sections = daemon_sections(daemon={"driver_watchdog_ms": 20.0})
        daemon, _, sock = start_daemon(tmp_path, info, sections, "--autostart")
        wait_for(lambda: (s := status(sock))["mode"] == "RUNNING" and s["cycle"] > 1000, 30.0, "balancing")
        daemon.signal(signal.SIGKILL)
        daemon.wait()
        time.sleep(0.3)  # rig time goes on without the host: the watchdog's expiry and after, in the record
    finally:
        rig.stop()
    truth, _ = rig.truth()
    last_command = float(truth["cmd_t"][truth["cmd_fresh"] > 0].max())
    reasons = list(truth["transition_reason"])
    assert "watchdog expired" in reasons
    expired = float(truth["transition_t"][reasons.index("watchdog expired")])
    h = 1.0 / 10_000.0
    assert expired - last_command <= 0.020 + h + 1e-9, (expired, last_command)
    assert motor_driven_after(truth, expired) == 0  # no longer driving: braked or coasting
    print(f"watchdog: last COMMAND at {last_command:.4f} s, motor off at {expired:.4f} s "
          f"({1000 * (expired - last_command):.2f} ms later)")


def test_the_motor_off_check_fails_for_a_rig_that_keeps_driving():
    """The oracle of the test above can fail: a step log that drives after the moment is
    caught, and one with no step after it cannot pass by saying nothing."""
    t = np.arange(1, 1001) * 1e-4
    driving = {"step_t": t, "step_mode": np.ones(1000, dtype=int)}
    assert motor_driven_after(driving, 0.05) > 0
    braked = {"step_t": t, "step_mode": np.where(t > 0.05, 2, 1)}
    assert motor_driven_after(braked, 0.05) == 0
    with pytest.raises(AssertionError, match="nothing to judge"):
        motor_driven_after(braked, 0.5)


@pytest.mark.parametrize("moment", range(20))
def test_sigterm_at_any_moment_of_start_up_exits_clean_with_the_driver_never_enabled(tmp_path, moment):
    """SIGTERM at a random moment between launch and shortly after READY (with
    --autostart: the handshake, the ENABLE): a clean exit every time, and the driver is not
    enabled afterwards. A signal before the handlers exist (the interpreter's first ~50 ms)
    kills a process that has done nothing yet: the daemon's first line says when they are."""
    rng = random.Random(moment)
    rig = start_rig(tmp_path, rig_doc(initial={"theta": 0.02}), 60)
    try:
        info = rig.wait_ready()
        config = daemon_config(tmp_path, info, daemon_sections())
        daemon = DaemonProcess(tmp_path, config, "--autostart")
        time.sleep(rng.uniform(0.0, 2.5))
        daemon.signal(signal.SIGTERM)
        rc, stdout, stderr = daemon.wait()
        time.sleep(0.2)
    finally:
        rig.stop()
    if rc == -signal.SIGTERM:
        assert "starting (pid" not in stderr, stderr  # only before the handlers were in place
    else:
        assert rc == 0, stderr[-2000:]
        assert "Traceback" not in stderr
    truth, summary = rig.truth()
    assert summary["rig"]["final_state"] != "ENABLED", summary["rig"]["transitions"]


# -- the control socket and the rig's ownership -------------------------------------------------
@retried()
def test_a_second_daemon_is_refused_before_the_wire_and_the_first_keeps_balancing(tmp_path):
    rig = start_rig(tmp_path, rig_doc(initial={"theta": 0.02}), 120)
    try:
        info = rig.wait_ready()
        daemon, config, sock = start_daemon(tmp_path, info, daemon_sections(), "--autostart")
        cycling_for(sock, 1000)
        second = subprocess.run([*RTCTL, "daemon", "--config", str(config), "--autostart"], capture_output=True,
                                text=True, timeout=60)
        assert second.returncode == 1 and "rtctl: refused:" in second.stderr and "Traceback" not in second.stderr
        assert "driver answered" not in second.stderr  # it never reached the wire
        after = cycling_for(sock, status(sock)["cycle"] + 1000)
        assert after["mode"] == "RUNNING" and after["fault"] is None, after
        daemon.signal()
        rc, _, stderr = daemon.wait()
    finally:
        rig.stop()
    assert rc == 0, stderr[-2000:]


@retried()
def test_a_flood_of_control_connections_does_not_disturb_the_loop(tmp_path):
    """200 connections at once, a 10 MB line, JSON that is not an object, while balancing:
    every request is answered or refused, and the loop does not trip."""
    rig = start_rig(tmp_path, rig_doc(initial={"theta": 0.02}), 120)
    replies: list[dict] = []
    try:
        info = rig.wait_ready()
        daemon, config, sock = start_daemon(tmp_path, info, daemon_sections(), "--autostart")
        begun = cycling_for(sock, 1000)["cycle"]
        with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:  # JSON that is not an object
            s.settimeout(5.0)
            s.connect(sock)
            s.sendall(b'[1, 2]\nnull\n42\nnot json\n')
            data = b""
            while data.count(b"\n") < 4:
                data += s.recv(65536)
        answers = [json.loads(line) for line in data.splitlines()]
        assert [a["ok"] for a in answers] == [False] * 4
        assert all("JSON object" in a["error"] for a in answers[:3]) and "not JSON" in answers[3]["error"]
        stop = threading.Event()

        def client() -> None:
            while not stop.is_set():
                try:
                    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
                        s.settimeout(5.0)
                        s.connect(sock)
                        s.sendall(b'{"cmd": "status"}\n[1, 2]\nnull\n')
                        data = b""
                        while data.count(b"\n") < 3:
                            chunk = s.recv(65536)
                            if not chunk:
                                break
                            data += chunk
                        replies.extend(json.loads(line) for line in data.splitlines())
                except OSError:
                    pass

        idle = []
        for _ in range(200):  # idle connections, held open
            s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
            try:
                s.connect(sock)
                idle.append(s)
            except OSError:
                s.close()
        # daemon threads, stopped in finally: a failure here must not leave them flooding
        # (non-daemon ones kept a failed run's pytest alive, and the machine busy, for good)
        threads = [threading.Thread(target=client, daemon=True) for _ in range(8)]
        for thread in threads:
            thread.start()
        try:
            with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as big:
                big.settimeout(10.0)
                # under the flood the listen backlog can be full: a Unix socket with a timeout
                # is non-blocking, and its connect is then refused (EAGAIN) instead of waiting;
                # the OS refusing a connection of a flood is not the daemon's failure: again
                deadline = time.monotonic() + 10.0
                while True:
                    try:
                        big.connect(sock)
                        break
                    except BlockingIOError:
                        if time.monotonic() > deadline:
                            raise
                        time.sleep(0.01)
                try:
                    big.sendall(b"x" * (10 << 20) + b"\n")
                except OSError:
                    pass  # the daemon closed it after the limit: that is the point
            time.sleep(3.0)
        finally:
            stop.set()
            for thread in threads:
                thread.join()
            for s in idle:
                s.close()
        after = cycling_for(sock, begun + 4000)
        daemon.signal()
        rc, _, stderr = daemon.wait()
    finally:
        rig.stop()
    assert after["mode"] == "RUNNING" and after["fault"] is None, after
    assert rc == 0, stderr[-2000:]
    assert replies and all(isinstance(r, dict) and "ok" in r for r in replies)  # answered, or refused: busy


def test_bad_config_and_out_of_range_set_points_start_and_move_nothing(tmp_path):
    rig = start_rig(tmp_path, rig_doc(), 60)
    try:
        info = rig.wait_ready()
        bad = tmp_path / "bad.toml"
        bad.write_text(f'[transport]\nkind = "serial"\ndevice = "{info["serial_path"]}"\n[loop]\nrate_hz = 1e6\n')
        out = subprocess.run([*RTCTL, "daemon", "--config", str(bad), "--autostart"], capture_output=True, text=True,
                             timeout=60)
        assert out.returncode == 2 and "loop.rate_hz" in out.stderr and "Traceback" not in out.stderr
        daemon, config, sock = start_daemon(tmp_path, info, daemon_sections())
        refused = ctl(config, "setpoint", "x=0.9")
        state = json.loads(ctl(config, "status", "--json").stdout)
        daemon.signal()
        daemon.wait()
    finally:
        rig.stop()
    assert refused.returncode == 1 and "outside the soft limits" in refused.stderr
    assert state["mode"] == "IDLE" and state["reference_m"] == 0.0
    truth, _ = rig.truth()
    assert "enable" not in list(truth["transition_reason"])  # the driver was never enabled
    assert np.allclose(truth["sync_x"][:, 0] if len(truth["sync_t"]) else 0.0, 0.0)


@retried()
def test_cartpole_balances_at_2_khz(tmp_path):
    doc = rig_doc(initial={"theta": 0.1})
    sections = daemon_sections(rate_hz=2000.0, loop={"max_missed_sensors": 100}, realtime={"cpu_dma_latency_us": 0})
    summary, log, truth = batch_run(tmp_path, doc, sections, 12.0)
    t = since_release(truth)
    steady = (t > 5.0) & (t < 12.0)
    p99_theta = float(np.percentile(np.abs(truth["sync_x"][steady, 1]), 99))
    print(f"2 kHz: {summary['counters']['cycles']} cycles, {summary['counters']['overruns']} overruns, "
          f"steady p99 |theta| {p99_theta:.4f} rad")
    assert summary["fault"] is None and summary["counters"]["cycles"] > 20_000
    assert p99_theta < 0.005
