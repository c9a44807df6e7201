"""``rtctl daemon``: the lab daemon on the rig PC.

It owns the loop, the driver link, the telemetry writer and a local control socket
(Unix domain, mode 0660 by default, no network listener). Commands from the socket
(``rtctl ctl``) are queued and carried out by the loop's thread between cycles,
checked against the mode table (:mod:`rtctl.runtime.modes`).

Start-up, in the order that keeps the driver safe (nothing reaches the wire before the
daemon owns the rig):

1. the signal handlers (installed by the CLI before anything heavy is imported:
   :func:`rtctl.runtime.daemon_signals.install_stop_signals`, which states the rule for each
   signal); until the link is open a stop signal ends start-up at once, after that it
   requests a safe stop that every step checks;
2. every path checked (telemetry directory, socket directory, trajectory directory);
3. the rig's lock (``<socket>.lock``, flock): a second daemon on the same config is
   refused here, before it could talk to the driver;
4. the loop built (kernel, estimator, compiled decision: no wire traffic), the
   telemetry run directory, the control socket bound; under systemd only a config that
   ``rtctl build`` built (:mod:`rtctl.runtime.build_stamp`): a first start never compiles there;
5. the link opened (pyserial with ``exclusive=True``), HELLO, watchdog and limits;
6. ready: ``READY=1`` to systemd (sd_notify), a ``ready`` line on stderr; the loop
   thread pets systemd's watchdog (``WatchdogSec``) while it runs.

Any failure of a part the loop relies on is a trip with its reason: telemetry (disk
full, its run directory removed), the control socket (its thread, or its file removed or
replaced: ctl could no longer reach it), the link. Shutdown always completes: force 0 and
driver disabled, telemetry drained and exported, socket and lock removed, the summary
written.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import fcntl
import logging
import math
import os
import queue
import sys
import threading
import time
from pathlib import Path
from typing import Any, Callable

import numpy as np

from ..config import ConfigError, ReferenceSection, RigConfig, config_from_mapping
from ..jsonout import strict_dumps
from .control_socket import ControlServer, SocketPathError, SocketTaken, prepare_socket_path
from .daemon_signals import StartupInterrupted, StopSignals
from .journal import EVENTS_FILE, DaemonLog
from .live_child import LiveView
from .modes import COMMANDS, CommandRefused, Mode
from .provenance import write_provenance
from .realtime import CpuTaken, GcGuard, apply_realtime, demote_current_thread, refuse_taken_cpus
from .rig_model import check_setpoint
from .stalls import stall_report
from .telemetry import STEM, TelemetryWriter, load, new_run_dir

AUTOSTART_SETTLE_CYCLES = 50  # --autostart swingup: cycles armed before the swing (an estimate to judge by)
REQUEST_TIMEOUT_S = 2.0   # a queued command the loop has not taken by then is dropped, never run late
MAX_TRAJECTORY_BYTES = 64 * 1024
HELPER_STACK_BYTES = 1 << 20  # the helper threads' stacks (under mlockall every byte is locked)
SUMMARY_WINDOW_S = 600.0      # the summary's performance figures are of the run's newest 10 minutes
PERFORMANCE_COLUMNS = ("cycle", "mode", "overrun", "skipped", "sensor_ok", "lateness_us", "est_theta", "force_cmd")


class Notifier:
    """systemd's notify protocol (the ``sdnotify`` library's socket): READY, STATUS,
    STOPPING and the watchdog, petted from the loop's thread at half of ``WatchdogSec``.

    Never blocking: a datagram socket whose reader does not read (systemd busy, a test
    harness done with READY=1) holds only a few messages (net.unix.max_dgram_qlen, 10 by
    default), and a blocking send then froze the loop's thread mid-run. A message that
    does not fit is dropped and counted (:attr:`dropped`)."""

    def __init__(self) -> None:
        import sdnotify

        self._socket = sdnotify.SystemdNotifier().socket  # None without NOTIFY_SOCKET
        if self._socket is not None:
            self._socket.setblocking(False)
        self.dropped = 0
        usec = os.environ.get("WATCHDOG_USEC", "")
        pid = os.environ.get("WATCHDOG_PID", "")
        mine = not pid or pid == str(os.getpid())
        self.interval_ns = int(usec) * 500 if usec.isdigit() and int(usec) > 0 and mine else 0
        self._next_ns = 0

    def notify(self, state: str) -> None:
        if self._socket is None:
            return
        try:
            self._socket.send(state.encode("utf-8", "replace"))
        except OSError:  # full (EAGAIN), or the reader gone: systemd's watchdog judges a loop that stopped
            self.dropped += 1

    def pet(self) -> None:
        """WATCHDOG=1 when due (cheap to call every cycle)."""
        if self.interval_ns:
            now = time.monotonic_ns()
            if now >= self._next_ns:
                self._next_ns = now + self.interval_ns
                self.notify("WATCHDOG=1")


def _check_writable_dir(path: Path, what: str, key: str) -> None:
    try:
        path.mkdir(parents=True, exist_ok=True)
    except FileExistsError:
        raise ConfigError(f"{key}: {what} {path} is a file, not a directory") from None
    except OSError as exc:
        raise ConfigError(f"{key}: cannot create the {what} {path}: {exc.strerror}") from None
    if not os.access(path, os.W_OK | os.X_OK):
        raise ConfigError(f"{key}: the {what} {path} is not writable by this user")


def measured_state(loop: Any) -> dict[str, dict[str, Any]] | None:
    """The loop's latest estimate of each state, by the plant's state names, with its unit:
    what the encoders say (None before the loop cycles: no SENSOR, no estimate). Read
    from the socket's thread while the loop writes it: a display, one cycle old at worst."""
    if loop.mode == Mode.IDLE or loop.k == 0:
        return None
    values = np.array(loop.xctl, dtype=np.float64)  # a copy: the loop goes on writing
    n = loop.plant.n
    units = {channel.coordinate: channel.unit for channel in (loop.rig.actuated, loop.rig.unactuated)}
    names = loop.plant.state_names
    return {names[i]: {"value": float(values[i]), "unit": units.get(i % n, "") + ("/s" if i >= n else "")}
            for i in range(2 * n)}


def last_counts(loop: Any) -> dict[str, int] | None:
    """The raw counts of the newest SENSOR (its low 16 bits, as on the wire), None before one."""
    from .decision_io import LAST_CART, LAST_PEND

    io = loop.decision.io
    if loop.mode == Mode.IDLE or loop.k == 0 or not np.isfinite(io[LAST_CART]):
        return None
    return {"cart": int(io[LAST_CART]), "pend": int(io[LAST_PEND])}


class DaemonRefused(RuntimeError):
    """The daemon will not start (the rig is taken, a path is unusable); one line."""


class RigLock:
    """An exclusive lock on ``<socket>.lock``: one daemon per rig, taken before the link."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.fd: int | None = None

    def acquire(self) -> None:
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(fd, 32, 0).decode(errors="replace").strip() or "?"
            os.close(fd)
            raise DaemonRefused(f"another daemon (pid {holder}) holds {self.path}: this rig is taken; "
                                f"nothing was sent to the driver") from None
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        self.fd = fd

    def release(self) -> None:
        # The file stays: unlinking a lock file lets two daemons lock two different inodes.
        if self.fd is not None:
            os.close(self.fd)
            self.fd = None


class Daemon:
    """One rig: loop + link + telemetry + control socket."""

    def __init__(self, cfg: RigConfig, *, signals: StopSignals | None = None,
                 link_factory: Callable[..., Any] | None = None,
                 say: Callable[[str], None] | None = None, config_path: str | Path | None = None) -> None:
        """``config_path``: the rig config file ``cfg`` was read from (copied into the run)."""
        self.cfg = cfg
        self.config_path = config_path
        self.signals = signals or StopSignals()
        self.stop_requested = self.signals.requested
        self._link_factory = link_factory
        # every line and event, written by a thread of its own (stderr or journald, events.jsonl)
        self.log = DaemonLog(say, on_error=self._helper_failed, on_start=self._demote)
        self.loop = None
        self.link = None
        self.events: list[dict[str, Any]] = []
        self.requests: queue.SimpleQueue = queue.SimpleQueue()
        self.writer: TelemetryWriter | None = None
        self.server: ControlServer | None = None
        self.live: LiveView | None = None
        self.lock = RigLock(Path(cfg.daemon.socket + ".lock"))
        self.run_dir: Path | None = None
        self.realtime = None
        self.notifier = Notifier()  # before the first event
        self.failure: str | None = None  # a helper that failed (its reason becomes a trip)
        self.started_ns = time.monotonic_ns()
        self._stall_at_fault: dict[str, Any] | None = None  # the stall verdict when the loop tripped
        self._autostart_at_k: int | None = None  # --autostart swingup: the cycle it is asked at
        self.problems: list[str] = []  # what went wrong before shutdown (an autostart refused), for the summary
        self._summary: dict[str, Any] | None = None

    # -- events -------------------------------------------------------------------------
    def say(self, line: str, level: int = logging.INFO) -> None:
        """One line to the log (stderr, or journald at its priority), never waiting."""
        self.log.log(level, line)

    def _event(self, text: str, kind: str = "note", level: int | None = None, **fields: Any) -> None:
        """An event: in the status (the last 200), the log at its level and events.jsonl.
        kind: note, mode, fault, command or signal (docs/telemetry.md)."""
        cycle = self.loop.k if self.loop is not None else 0
        now = time.time()
        event = {"t_unix": now, "cycle": cycle, "kind": kind, "text": text, **fields}
        self.events.append({**event, "time": time.strftime("%H:%M:%S", time.localtime(now))})
        del self.events[:-200]
        if level is None:
            level = (logging.ERROR if kind == "fault" else
                     logging.WARNING if text.startswith("warning") else logging.INFO)
        self.log.log(level, f"rtctl daemon: {text}", event)
        self.notifier.notify(f"STATUS={text}")  # systemctl status shows the latest

    def _clock_started(self, k: int, start_unix_ns: int) -> None:
        """From the loop: a run's deadline clock starts at cycle ``k`` (deadline_ns 0 is
        ``start_unix_ns`` of wall-clock time), for readers that want each cycle's wall time."""
        if self.writer is not None:
            starts = [*self.writer.meta.get("clock_starts", []), {"cycle": k, "start_unix_ns": start_unix_ns}]
            self.writer.meta["clock_starts"] = starts  # a new list: the writer copies the dict
            if self.writer.meta.get("start_unix_ns") is None:
                self.writer.meta["start_unix_ns"] = start_unix_ns
        self._event(f"deadline clock starts at cycle {k}", "clock", logging.DEBUG, start_unix_ns=start_unix_ns)

    def _mode_changed(self, old: Mode, new: Mode, text: str) -> None:
        """From the loop (its thread): a mode change, a fault with its reason."""
        fields: dict[str, Any] = {"from": old.name, "to": new.name}
        if new == Mode.FAULT and self.loop is not None and self.loop.supervisor.fault is not None:
            self._event(text, "fault", reason=self.loop.supervisor.fault.reason, **fields)
        else:
            self._event(text, "mode", **fields)

    def _helper_failed(self, reason: str) -> None:
        """From a helper thread: the loop trips with this reason at its next cycle."""
        self.failure = reason
        if self.loop is not None:
            self.loop.helper_failure = reason

    def _demote(self) -> None:
        demote_current_thread(self.cfg.realtime.cpu_affinity)

    def stall(self) -> dict[str, Any]:
        """The run's longest stalls against the driver's watchdog, with their verdict; the
        one worded when the loop tripped, if a stall caused it (its holders are of then)."""
        if self._stall_at_fault is not None and self._stall_at_fault["text"]:
            return self._stall_at_fault
        rt = self.cfg.realtime
        granted = self.realtime.granted if self.realtime is not None else {}
        priority = int(granted.get("sched_fifo_priority", 0) or 0)
        cpus = rt.cpu_affinity or tuple(sorted(os.sched_getaffinity(0)))
        return stall_report(self.loop.stalls, self.cfg.daemon.driver_watchdog_ms, cpus, priority)

    # -- the control socket's side (its own thread) --------------------------------------
    def status(self) -> dict[str, Any]:
        """The loop, the driver and the counters, as the loop last left them."""
        loop = self.loop
        sup = loop.supervisor
        fault = sup.fault
        driver = loop.driver
        state, heard_ns = driver.latest_state()
        now = time.monotonic_ns()
        return {
            "ok": True, "mode": loop.mode.name, "cycle": loop.k, "plant": loop.plant.name,
            "controller": loop.controller_kind,
            "fault": None if fault is None else {"reason": fault.reason, "cycle": fault.cycle},
            "faults": [{"reason": f.reason, "cycle": f.cycle} for f in sup.history],
            "driver": {"state": state,
                       "state_age_s": None if not heard_ns else round((now - heard_ns) * 1e-9, 3),
                       "faults": driver.fault_names, "fault_cycles": dict(driver.fault_cycles),
                       "version": driver.version, "encoders": driver.encoders,
                       "reintroduce": driver.reintroduce or None},
            "stall": self.stall(),
            "counters": loop.all_counters(),
            "reference_m": float(loop.buf[loop.o_ref]),  # in the actuated coordinate's unit (reference's)
            "reference": {"name": loop.rig.actuated.name, "unit": loop.rig.actuated.unit},
            "state": measured_state(loop),
            "counts": last_counts(loop),
            "catch_window": {"coordinate": loop.rig.unactuated.name, "angle_rad": self.cfg.safety.catch_angle_rad,
                             "rate_rad_s": self.cfg.safety.catch_rate_rad_s,
                             "timeout_s": self.cfg.safety.catch_timeout_s},
            "swing": None if loop.swing is None else {
                "since_s": round(loop.swing_elapsed_s, 3), "budget_s": loop.swing.budget_s,
                "handover_rad": loop.swing.first_handover_rad if loop.decision.tracking else loop.swing.handover_rad,
                "retries_left": loop.decision.swing_retries,
                "law": "plan" if loop.decision.tracking else "energy"},
            "telemetry": None if self.run_dir is None else str(self.run_dir),
            "live": None if self.live is None else self.live.status(),
            "events": [f"{e['time']} {e['text']}" for e in self.events if e["kind"] != "clock"][-10:],
        }

    async def handle_request(self, request: dict[str, Any], peer: dict[str, int] | None = None) -> dict[str, Any]:
        """One request from the control socket: validated here, carried out by the loop;
        every command but status is recorded with its peer (pid, uid, gid) and its answer."""
        cmd = request.get("cmd")
        if cmd == "status":
            return self.status()
        reply = await self._handle_command(cmd, request)
        who = "?" if peer is None else f"pid {peer.get('pid')} uid {peer.get('uid')}"
        answer = reply.get("did") or reply.get("error") or f"mode {reply.get('mode')}"
        self._event(f"operator {cmd!s:.40} from {who}: {'done' if reply.get('ok') else 'refused'}: {answer}",
                    "command", logging.INFO if reply.get("ok") else logging.WARNING,
                    cmd=str(cmd)[:40], arg=request.get("arg"), peer=peer, ok=bool(reply.get("ok")), reply=answer)
        return reply

    async def _handle_command(self, cmd: Any, request: dict[str, Any]) -> dict[str, Any]:
        if cmd not in COMMANDS:
            return {"ok": False, "error": f"unknown command {cmd!r}; commands: {', '.join(COMMANDS)}"}
        arg = request.get("arg")
        try:
            if cmd == "setpoint":
                if isinstance(arg, bool) or not isinstance(arg, (int, float)):
                    raise ValueError(f"setpoint needs a number, got {arg!r}")
                name = request.get("name", self.loop.rig.actuated.name)
                arg = check_setpoint(self.loop.rig, str(name), float(arg))
            elif cmd == "trajectory":
                arg = reference_from_file(self.cfg, arg)
        except (ConfigError, TypeError, ValueError) as exc:
            return {"ok": False, "error": str(exc), "mode": self.loop.mode.name}
        done: concurrent.futures.Future = concurrent.futures.Future()
        self.requests.put((cmd, arg, done, time.monotonic() + REQUEST_TIMEOUT_S))
        try:
            return await asyncio.wait_for(asyncio.wrap_future(done), REQUEST_TIMEOUT_S + 0.5)
        except asyncio.TimeoutError:
            return {"ok": False, "error": f"the loop did not take the command within {REQUEST_TIMEOUT_S:g} s "
                                          f"(it was dropped, not run)", "mode": self.loop.mode.name}

    # -- the loop's side ----------------------------------------------------------------
    def _execute(self, cmd: str, arg: Any) -> dict[str, Any]:
        loop = self.loop
        before = loop.mode
        try:
            loop.command(cmd, arg)
        except CommandRefused as exc:
            return {"ok": False, "error": str(exc), "mode": loop.mode.name}
        return {"ok": True, "mode": loop.mode.name, "did": what_it_did(cmd, arg, before, loop)}

    def handle_commands(self) -> None:
        """Run queued commands (in the loop thread, at a cycle boundary)."""
        while True:
            try:
                cmd, arg, done, expires = self.requests.get_nowait()
            except queue.Empty:
                return
            if time.monotonic() > expires:
                continue  # its client was told it was dropped
            if not done.done():
                done.set_result(self._execute(cmd, arg))

    def _after_cycle(self) -> None:
        if self._autostart_at_k is not None and self.loop.k >= self._autostart_at_k:
            self._autostart_at_k = None
            self._autostart_swingup()
        self.notifier.pet()
        if self.signals.ignored:
            self._say_ignored_signals()

    def _autostart_swingup(self) -> None:
        """``--autostart swingup``, a few cycles after arming (the loop has an estimate of the
        pendulum to judge it hanging by); refused, a batch run stops (nobody can start it)."""
        try:
            self.loop.command("swingup")
        except CommandRefused as exc:
            self._event(f"autostart: {exc}")
            self.problems.append(f"autostart: {exc}")
            if self.server is None:
                self.stop_requested.set()

    def _say_ignored_signals(self) -> None:
        for name in self.signals.take_ignored():
            self._event(f"{name} ignored (the daemon stops safely on SIGTERM, SIGINT, SIGHUP or SIGQUIT)",
                        "signal", logging.WARNING, signal=name)

    # -- life cycle -----------------------------------------------------------------------
    def _prepare_offline(self, with_socket: bool) -> None:
        """Everything before the wire: paths, the lock, the loop, telemetry, the socket."""
        cfg = self.cfg
        telemetry_root = Path(cfg.telemetry.path)
        _check_writable_dir(telemetry_root, "telemetry directory", "telemetry.path")
        if not Path(cfg.daemon.trajectory_dir).is_dir():
            raise ConfigError(f"daemon.trajectory_dir: {cfg.daemon.trajectory_dir} is not a directory")
        socket_path = Path(cfg.daemon.socket)
        try:
            prepare_socket_path(socket_path)
        except SocketPathError as exc:
            raise ConfigError(f"daemon.socket: {exc}") from None
        except SocketTaken as exc:
            raise DaemonRefused(str(exc)) from None
        with self.signals.deferred():
            self.lock.acquire()
        from .build_stamp import NotBuilt, require_built
        from .loop import ControlLoop

        try:
            require_built(cfg, self.config_path or "the rig config")
        except NotBuilt as exc:
            raise DaemonRefused(str(exc)) from None

        self.loop = ControlLoop(cfg, link=None)
        rig = self.loop.rig
        self.loop.on_event = self._event
        self.loop.on_mode = self._mode_changed
        self.run_dir = new_run_dir(telemetry_root)
        threading.stack_size(HELPER_STACK_BYTES)
        self.log.open_events(self.run_dir / EVENTS_FILE)
        with self.signals.deferred():
            self.log.start()
        provenance = write_provenance(self.run_dir, cfg, self.config_path)
        self.loop.on_clock_start = self._clock_started
        self.writer = TelemetryWriter(self.loop.ring, self.run_dir / STEM, mat=cfg.telemetry.mat,
                                      meta={"plant": self.loop.plant.name, "rate_hz": cfg.loop.rate_hz,
                                            "controller": self.loop.controller_kind,
                                            "input_limit": rig.input_limit,
                                            "travel_soft_limit": rig.travel_limit
                                            if math.isfinite(rig.travel_limit) else None,
                                            "angle_window_rad": rig.angle_window,
                                            "start_unix_ns": None, "provenance": provenance},
                                      on_error=lambda text: self._helper_failed(f"telemetry: {text}"),
                                      on_start=self._demote, rotate_bytes=cfg.telemetry.rotate_bytes,
                                      rotate_s=cfg.telemetry.rotate_s)
        with self.signals.deferred():
            self.writer.start()
        self._event(f"telemetry: {self.run_dir}")
        if with_socket:
            self.server = ControlServer(socket_path, self.handle_request, mode=cfg.daemon.socket_mode,
                                        max_clients=cfg.daemon.max_clients, on_thread_start=self._demote,
                                        on_failure=self._helper_failed)
            with self.signals.deferred():
                self.server.start()
        if cfg.live.enabled:
            self._start_live()

    def _start_live(self) -> None:
        """The live view, before the wire; a failure is said, never a trip (the loop does
        not rely on it)."""
        try:
            with self.signals.deferred():
                self.live = LiveView(self.run_dir, self.cfg.live, self.config_path)
        except OSError as exc:
            self._event(f"warning: the live view did not start: {exc}")
            return
        problem = self.live.wait_started()
        if problem:
            self._event(f"warning: {problem}")
        else:
            self._event(f"live view: {'  '.join(self.live.urls)}")

    def _open_link(self) -> None:
        from .link import open_link

        factory = self._link_factory or open_link
        self.link = factory(self.cfg.transport, self.cfg.rig.node_id)
        self.loop.link = self.link

    def serve(self, *, autostart: bool | str = False, duration_s: float | None = None,
              with_socket: bool = True) -> dict[str, Any]:
        """Run until a stop signal, ``duration_s`` of cycling, or (without a socket) a stop
        or fault; then stop safely. ``autostart``: arm, then "start" (True) or "swingup"
        (once the loop has an estimate to judge the pendulum hanging by).
        StartupInterrupted/DaemonRefused/ConfigError/OSError may end start-up (before the
        link, nothing to undo on the wire)."""
        try:
            try:
                refuse_taken_cpus(self.cfg.realtime)  # at once, not after the loop is built
                self._prepare_offline(with_socket)
                self.realtime = apply_realtime(self.cfg.realtime)  # checks again, for a task started since
            except CpuTaken as exc:
                raise DaemonRefused(f"{exc}; nothing was sent to the driver") from None
            self.realtime.warn(lambda line: self.say(line, logging.WARNING))
            self.signals.on_wire = True  # from here a signal only requests the safe stop
            if self.stop_requested.is_set():
                raise StartupInterrupted(self.signals.signal_name)
            self._open_link()
            report = self.loop.handshake(should_stop=self.stop_requested.is_set)
            if report is None:
                raise StartupInterrupted(self.signals.signal_name)
            self._event(f"driver answered: {report}")
            self.notifier.notify(f"READY=1\nSTATUS=IDLE, {self.loop.plant.name}")
            deadband = self.loop.rig.deadband
            self._event(f"ready: {self.loop.plant.name}, {self.loop.controller_kind} controller at "
                        f"{self.cfg.loop.rate_hz:g} Hz"
                        + (f"; COMMANDs step over a {deadband:g} {self.loop.rig.input_unit} motor dead zone"
                           if deadband > 0 else "")
                        + (f"; socket {self.cfg.daemon.socket}" if with_socket else ""))
            if autostart and not self.stop_requested.is_set():
                try:
                    self.loop.command("arm")
                    if autostart == "swingup":
                        self._autostart_at_k = self.loop.k + AUTOSTART_SETTLE_CYCLES
                    else:
                        self.loop.command("start")
                except CommandRefused as exc:
                    self._event(f"autostart: {exc}")
                    self.problems.append(f"autostart: {exc}")
                    if not with_socket:
                        return self.shutdown_once()  # nobody could arm it by hand
            self._run(duration_s, batch=not with_socket)
            if self.stop_requested.is_set():
                self._event(f"{self.signals.signal_name or 'a signal'}: the safe stop")
        except StartupInterrupted:
            self._event(f"{self.signals.signal_name or 'a signal'} during start-up: stopped before the driver "
                        f"was enabled")
        finally:
            summary = self.shutdown_once()
        return summary

    def shutdown_once(self) -> dict[str, Any]:
        """:meth:`shutdown`, whichever path gets there first; its summary afterwards."""
        if self._summary is None:
            self._summary = self.shutdown()
        return self._summary

    def _run(self, duration_s: float | None, *, batch: bool) -> None:
        loop = self.loop
        end = None if duration_s is None else time.monotonic() + duration_s
        while not self.stop_requested.is_set():
            remaining = None if end is None else end - time.monotonic()
            if remaining is not None and remaining <= 0:
                break
            if self.failure is not None and loop.supervisor.fault is None:
                loop.supervisor.trip(self.failure, loop.k)
                if loop.mode != Mode.FAULT:
                    loop.trip_now(self.failure)
            if loop.cycling:
                with GcGuard(self.cfg.realtime.gc):
                    loop.run(duration_s=remaining, should_stop=self.stop_requested.is_set,
                             handle_commands=self.handle_commands, after_cycle=self._after_cycle)
                    if loop.cycling:
                        # stopped by a signal or the duration: force 0 and disable at once,
                        # before anything (the collector coming back, files) can delay it
                        # past the driver's watchdog
                        loop.stop()
                if loop.mode == Mode.FAULT and self._stall_at_fault is None:
                    self._stall_at_fault = self.stall()  # the holders of the moment, not of the summary's
                    if self._stall_at_fault["text"]:
                        self._event(f"why: {self._stall_at_fault['text']}")
                self.notifier.notify(f"STATUS={loop.mode.name}")
                continue
            if loop.mode != Mode.FAULT:
                self._stall_at_fault = None  # reset: the next fault gets its own verdict
            if batch and loop.mode in (Mode.FAULT, Mode.STOPPED):
                break  # a batch run (no socket): nobody can reset or restart it
            if loop.link_dead:
                break  # nothing can reach the driver again: exit, and let systemd restart it
            self.notifier.pet()
            if self.signals.ignored:
                self._say_ignored_signals()
            loop.listen(0.02)  # STATUS heartbeats, a rebooted driver: the status stays true while idle
            self.handle_commands()

    def shutdown(self) -> dict[str, Any]:
        """Safe stop: force 0 and driver disabled, telemetry drained and exported, socket
        and lock removed. Every step runs whatever the others did."""
        problems: list[str] = list(self.problems)
        self.notifier.notify("STOPPING=1")
        loop = self.loop
        if loop is not None and self.link is not None and loop.mode not in (Mode.IDLE, Mode.STOPPED):
            try:
                loop.stop()
            except OSError as exc:
                problems.append(f"link: {exc} (the driver's watchdog stops the motor)")
        if self.realtime is not None and self.realtime.granted:
            # the motor is off: the files and the summary are ordinary work, which at the loop's
            # FIFO priority on its CPU stalled a second rig's loop or rig there for 143 ms
            demote_current_thread(self.cfg.realtime.cpu_affinity)
        if loop is not None and loop.link_dead:
            problems.append("the driver's link was lost (the driver's watchdog stopped the motor)")
        fault = None if loop is None or loop.supervisor.fault is None else loop.supervisor.fault.__dict__
        files: dict[str, str] = {}
        if self.writer is not None:
            files = self.writer.stop({"events": self.events, "fault": fault,
                                      "faults": [] if loop is None else [f.__dict__ for f in loop.supervisor.history]})
            if self.writer.error:
                problems.append(f"telemetry: {self.writer.error}")
        if self.live is not None:
            try:
                self.live.stop()
            except OSError as exc:
                problems.append(f"live view: {exc}")
        if self.server is not None:
            try:
                self.server.close()
            except OSError as exc:
                problems.append(f"control socket: {exc}")
        if self.link is not None:
            try:
                self.link.close()
            except OSError as exc:
                problems.append(f"link close: {exc}")
        try:
            self.lock.release()
        except OSError as exc:
            problems.append(f"lock: {exc}")
        summary: dict[str, Any] = {
            "files": files, "run_dir": None if self.run_dir is None else str(self.run_dir),
            "counters": {} if loop is None else loop.all_counters(),
            "stall": None if loop is None else self.stall(),
            "mode": "IDLE" if loop is None else loop.mode.name, "fault": fault,
            "stopped_by": self.signals.signal_name or None, "problems": problems,
            "realtime": None if self.realtime is None else {"granted": self.realtime.granted,
                                                            "refused": self.realtime.refused},
        }
        if files.get("npz") and loop is not None:
            try:
                # the newest rows only: a week-long run's telemetry does not fit in (locked) memory
                newest = load(self.run_dir, last_rows=int(SUMMARY_WINDOW_S * self.cfg.loop.rate_hz),
                              columns=PERFORMANCE_COLUMNS)
                summary["performance"] = performance(newest, self.cfg.loop.rate_hz)
                summary["performance"]["from_cycle"] = int(newest["cycle"][0]) if len(newest["cycle"]) else None
                summary["performance"]["input_unit"] = loop.rig.input_unit
            except (OSError, ValueError, KeyError) as exc:
                problems.append(f"performance: {exc}")
        if self.run_dir is not None:
            try:
                (self.run_dir / "summary.json").write_text(strict_dumps(summary, indent=1, default=str))
            except OSError as exc:
                problems.append(f"summary: {exc.strerror}")
        for text in problems:
            self.say(f"rtctl daemon: {text}", logging.ERROR)
        self.log.close()
        return summary


def what_it_did(cmd: str, arg: Any, before: Mode, loop: Any) -> str:
    """One sentence on what a command that was carried out did, in the mode it found:
    a set point taken while the law does not run says when it will act."""
    mode = loop.mode
    if cmd == "stop":
        if before == Mode.FAULT:
            return "force 0 and the driver disabled; the FAULT stays latched (reset clears it)"
        return f"force 0 and the driver disabled ({before.name} -> {mode.name})"
    if cmd in ("setpoint", "trajectory"):
        what = (f"set point {loop.rig.actuated.name} = {arg:g} {loop.rig.actuated.unit}" if cmd == "setpoint"
                else "trajectory loaded")
        if mode == Mode.RUNNING:
            return f"{what}: the reference moves there now, rate-limited"
        if mode == Mode.FAULT:
            return f"{what}, kept for the next run: the loop is in FAULT, nothing moves (reset, arm, start)"
        return f"{what}, kept: it acts once the law runs (now {mode.name})"
    if cmd == "encoders":
        return "the loop cycles with the driver IDLE: x and theta are live in status; stop ends the check"
    return f"{before.name} -> {mode.name}"


def reference_from_file(cfg: RigConfig, path: Any):
    """A trajectory file: a TOML [reference] table (kind, amplitude, period_s, ...),
    inside ``daemon.trajectory_dir``; ValueError/ConfigError with one line otherwise."""
    import tomllib

    from .reference import Reference

    if not isinstance(path, str) or not path:
        raise ValueError(f"trajectory needs a file path, got {path!r}")
    allowed = Path(cfg.daemon.trajectory_dir).resolve()
    target = (allowed / path).resolve()
    if not target.is_relative_to(allowed):
        raise ValueError(f"trajectory files must be in {allowed} (daemon.trajectory_dir); {path!r} is not")
    if not target.is_file():
        raise ValueError(f"no trajectory file {target}")
    if target.stat().st_size > MAX_TRAJECTORY_BYTES:
        raise ValueError(f"trajectory file {target} is larger than {MAX_TRAJECTORY_BYTES} bytes")
    try:
        data = tomllib.loads(target.read_bytes().decode("utf-8"))
    except (UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
        raise ValueError(f"{target.name} is not a TOML [reference] table: {exc}") from None
    table = data.get("reference", data)
    merged = config_from_mapping({"reference": table, "safety": cfg.safety.__dict__})
    ref: ReferenceSection = merged.reference
    return Reference(ref, cfg.dt)


def settling_time(t: np.ndarray, theta: np.ndarray, tol: float, hold_s: float) -> float | None:
    """First time after which |theta| stays within ``tol`` for ``hold_s`` (None: never).

    Not "stays until the end": a run goes on to impulses and reference moves, which
    are not part of settling from the catch."""
    inside = np.abs(theta) <= tol
    if len(t) == 0:
        return None
    dt = float(np.median(np.diff(t))) if len(t) > 1 else 1.0
    need = max(1, int(round(hold_s / dt)))
    run = 0
    for i, ok in enumerate(inside):
        run = run + 1 if ok else 0
        if run >= need:
            return float(t[i - need + 1])
    return None


def performance(log: dict[str, np.ndarray], rate_hz: float, tol_theta: float = 0.005) -> dict[str, Any]:
    """Balance figures from a telemetry log: settling time, RMS theta, force RMS, overruns."""
    mode = log["mode"]
    running = mode == int(Mode.RUNNING)
    out: dict[str, Any] = {"cycles": int(len(mode)), "overruns": int(np.sum(log["overrun"])),
                           "skipped_deadlines": int(np.sum(log["skipped"])),
                           "sensor_missing": int(np.sum(log["sensor_ok"] == 0))}
    lat = log["lateness_us"][np.isfinite(log["lateness_us"])]  # none on a lockstep bench
    if len(lat):
        out["lateness_us"] = {p: float(np.percentile(lat, q)) for p, q in (("p50", 50), ("p99", 99), ("max", 100))}
    if not running.any():
        return out
    th = log["est_theta"][running] if "est_theta" in log else np.zeros(0)
    force = log["force_cmd"][running]
    t = (log["cycle"][running] - log["cycle"][running][0]) / rate_hz
    settle = settling_time(t, np.nan_to_num(th, nan=math.inf), tol_theta, hold_s=3.0)
    half = len(th) // 2
    out.update({
        "balanced_s": float(t[-1]) if len(t) else 0.0,
        "settling_s": settle,
        "rms_theta_steady": float(np.sqrt(np.nanmean(th[half:] ** 2))) if half else None,
        "max_abs_theta_steady": float(np.nanmax(np.abs(th[half:]))) if half else None,
        "force_rms_steady": float(np.sqrt(np.mean(force[half:] ** 2))) if half else None,
        "force_peak": float(np.max(np.abs(force))) if len(force) else 0.0,
    })
    return out
