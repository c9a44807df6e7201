"""The simulated rig and the lab daemon as real processes, for ``rtctl demo`` and the tests.

The HIL rig (``python -m hil``) and the daemon (``python -m rtctl.cli daemon``) are
started as the user would start them, and meet only on the wire: a pty, or python-can's
udp_multicast inside the rig's private network namespace (the daemon then joins it
through ``python -m hil.netns --join``). Nothing here imports ``hil``: the rig is a
program, its results a ``.npz`` and a JSON file.

Readiness is awaited, never slept for: the rig writes its ``--ready-file``; the daemon
sends systemd's ``READY=1`` to the ``NOTIFY_SOCKET`` this harness binds for it, exactly
as it would under ``Type=notify``.
"""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import Any, Callable

import numpy as np


# Every process started here and not yet waited for: a test's teardown kills what is left
# (a failed assertion must not leave a daemon or a rig running).
LIVE: set[subprocess.Popen] = set()


def kill_leftovers() -> None:
    """Kill every process this harness started that is still running."""
    for proc in list(LIVE):
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        LIVE.discard(proc)


class HarnessError(RuntimeError):
    """A process did not come up (or died); the message says which and how."""


def _write_toml(path: Path, doc: dict[str, Any]) -> Path:
    import tomli_w

    path.write_text(tomli_w.dumps(doc))
    return path


class RigProcess:
    """``python -m hil`` on a config written from ``doc``; ``wait_ready`` gives its connect info.

    ``netns``: the rig makes its own private network namespace (``--netns``);
    ``join_netns_pid``: it runs in the namespace of that process instead (a second rig, node
    1, on the first one's udp_multicast bus). ``args``: more options (``--cpu 0``)."""

    def __init__(self, workdir: Path, doc: dict[str, Any], *, duration_s: float, netns: bool = False,
                 preexec: Callable[[], None] | None = None, name: str = "hil",
                 join_netns_pid: int | None = None, args: tuple[str, ...] = ()) -> None:
        if netns and join_netns_pid:
            raise ValueError("a rig either makes its own network namespace or joins one, not both")
        # absolute: the rig reads its config's paths relative to the config file
        self.workdir = workdir = Path(workdir).resolve()
        self.truth_path = workdir / f"{name}-truth.npz"
        self.summary_path = workdir / f"{name}-summary.json"
        doc = {**doc, "output": {**doc.get("output", {}), "truth": str(self.truth_path),
                                 "summary": str(self.summary_path)}}
        self.config_path = _write_toml(workdir / f"{name}.toml", doc)
        self.ready_file = workdir / f"{name}-ready.json"
        self.log_path = workdir / f"{name}.log"
        cmd = [sys.executable, "-m", "hil", "-c", str(self.config_path), "--ready-file", str(self.ready_file),
               "--duration", str(duration_s), "--quiet"]
        cmd += list(args)
        if netns:
            cmd.append("--netns")
        if join_netns_pid:
            cmd = [sys.executable, "-m", "hil.netns", "--join", str(join_netns_pid), "--", *cmd]
        self._log = open(self.log_path, "w")
        self.proc = subprocess.Popen(cmd, stdout=self._log, stderr=subprocess.STDOUT, preexec_fn=preexec)
        LIVE.add(self.proc)
        self.info: dict[str, Any] = {}

    def wait_ready(self, timeout_s: float = 120.0) -> dict[str, Any]:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self.ready_file.exists():
                self.info = json.loads(self.ready_file.read_text())
                return self.info
            if self.proc.poll() is not None:
                raise HarnessError(f"the HIL rig exited ({self.proc.returncode}) before it was ready: "
                                   f"{self.log_path.read_text()[-800:]}")
            time.sleep(0.02)
        raise HarnessError(f"the HIL rig was not ready within {timeout_s:g} s (see {self.log_path})")

    def release(self) -> None:
        """The hand lets go of the held plant (SIGUSR1)."""
        self.proc.send_signal(signal.SIGUSR1)

    def stop(self, timeout_s: float = 30.0) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
        try:
            return self.proc.wait(timeout=timeout_s)
        finally:
            LIVE.discard(self.proc)
            self._log.close()

    def truth(self) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        """The rig's ground truth (``hil.truth``'s arrays) and its summary."""
        with np.load(self.truth_path) as data:
            arrays = {name: data[name] for name in data.files if name != "summary_json"}
            summary = json.loads(str(data["summary_json"]))
        return arrays, summary


def transport_section(info: dict[str, Any]) -> dict[str, Any]:
    """The daemon's [transport] for a rig's connect info."""
    if info["transport"] == "serial":
        return {"kind": "serial", "interface": "serial", "device": info["serial_path"]}
    return {"kind": "can", "interface": info["interface"], "channel": info["channel"], "port": info["port"]}


def thread_states(pid: int) -> str:
    """Each thread of ``pid`` from /proc: name, state (R runs, S sleeps, D waits on I/O),
    CPU, scheduling policy and the CPU seconds it used; what a hung process was doing."""
    out = []
    tick = os.sysconf("SC_CLK_TCK")
    policies = {0: "OTHER", 1: "FIFO", 2: "RR", 3: "BATCH", 5: "IDLE"}
    try:
        tids = sorted(os.listdir(f"/proc/{pid}/task"), key=int)
    except OSError as exc:
        return f"unreadable ({exc.strerror})"
    for tid in tids:
        try:
            stat = Path(f"/proc/{pid}/task/{tid}/stat").read_text()
        except OSError:
            continue
        name = stat[stat.index("(") + 1:stat.rindex(")")]
        fields = stat[stat.rindex(")") + 2:].split()  # fields[0] is the state (field 3)
        cpu_s = (int(fields[11]) + int(fields[12])) / tick
        out.append(f"{tid} {name} {fields[0]} cpu {fields[36]} {policies.get(int(fields[38]), fields[38])} "
                   f"{cpu_s:.1f} s")
    return "; ".join(out)


SOCKET_PATH_MAX = 100  # AF_UNIX takes 107 bytes; a margin for the lock file beside it


def socket_path(workdir: Path, name: str) -> Path:
    """``workdir/name``, or, where that is too long for a Unix socket (a deep ``--out``), the
    same name in a short directory of its own under the temporary directory."""
    path = Path(workdir).resolve() / name
    if len(str(path)) <= SOCKET_PATH_MAX:
        return path
    short = Path(tempfile.gettempdir()) / f"rtctl-{hashlib.sha256(str(path.parent).encode()).hexdigest()[:12]}"
    short.mkdir(mode=0o700, exist_ok=True)
    return short / name


class DaemonProcess:
    """``rtctl daemon`` on ``config_path``; readiness through a NOTIFY_SOCKET of ours."""

    def __init__(self, workdir: Path, config_path: Path, *args: str, netns_pid: int | None = None,
                 preexec: Callable[[], None] | None = None, env: dict[str, str] | None = None,
                 name: str = "daemon") -> None:
        self.workdir = workdir
        self.notify_path = socket_path(workdir, f"{name}-notify.sock")
        self.notify_path.unlink(missing_ok=True)
        self._notify = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self._notify.bind(str(self.notify_path))
        cmd = [sys.executable, "-m", "rtctl.cli", "daemon", "--config", str(config_path), *args]
        if netns_pid:
            cmd = [sys.executable, "-m", "hil.netns", "--join", str(netns_pid), "--", *cmd]
        self.stdout_path, self.stderr_path = workdir / f"{name}.out", workdir / f"{name}.err"
        self._out, self._err = open(self.stdout_path, "w"), open(self.stderr_path, "w")
        self.started = time.monotonic()
        self.proc = subprocess.Popen(cmd, stdout=self._out, stderr=self._err, preexec_fn=preexec,
                                     env={**os.environ, "PYTHONFAULTHANDLER": "1", **(env or {}),
                                          "NOTIFY_SOCKET": str(self.notify_path)})
        LIVE.add(self.proc)
        self.notifications: list[tuple[float, str]] = []  # (monotonic time, message)

    def wait_ready(self, timeout_s: float = 120.0) -> float:
        """Seconds from launch to READY=1; HarnessError if the daemon exits or times out first."""
        return self.wait_notification("READY=1", timeout_s)

    def wait_notification(self, line: str, timeout_s: float = 120.0) -> float:
        """Seconds from launch to the first sd_notify message holding ``line`` (e.g.
        READY=1, STATUS=armed); HarnessError if the daemon exits or times out first."""
        for stamp, message in self.notifications:
            if line in message.split("\n"):
                return stamp - self.started
        deadline = time.monotonic() + timeout_s
        self._notify.settimeout(0.05)
        while time.monotonic() < deadline:
            try:
                message = self._notify.recv(4096).decode(errors="replace")
            except socket.timeout:
                if self.proc.poll() is not None:
                    raise HarnessError(f"the daemon exited ({self.proc.returncode}) before {line}: "
                                       f"{self.stderr()[-800:]}") from None
                continue
            stamp = time.monotonic()
            self.notifications.append((stamp, message))
            if line in message.split("\n"):
                return stamp - self.started
        raise HarnessError(f"no {line} from the daemon within {timeout_s:g} s: {self.stderr()[-800:]}")

    def stderr(self) -> str:
        self._err.flush()
        return self.stderr_path.read_text()

    def signal(self, signum: int = signal.SIGTERM) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signum)

    def wait(self, timeout_s: float = 60.0) -> tuple[int, str, str]:
        """(exit status, stdout, stderr) once the daemon has exited."""
        hung = ""
        try:
            rc = self.proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            hung = f"rtctl harness: the daemon had not exited {timeout_s:g} s after the signal; " \
                   f"its threads: {thread_states(self.proc.pid)}\n"
            rc = self._abort()
        LIVE.discard(self.proc)
        for stream in (self._out, self._err):
            stream.close()
        self._notify.close()
        self.notify_path.unlink(missing_ok=True)
        return rc, self.stdout_path.read_text(), self.stderr_path.read_text() + hung

    def _abort(self, grace_s: float = 5.0) -> int:
        """SIGABRT first (PYTHONFAULTHANDLER prints every thread's Python stack into the
        stderr file), SIGKILL if even that does not end it."""
        self.proc.send_signal(signal.SIGABRT)
        try:
            return self.proc.wait(timeout=grace_s)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            return self.proc.wait()

    def summary(self, stdout: str) -> dict[str, Any]:
        """The ``--json`` summary: stdout is exactly one JSON object."""
        return json.loads(stdout)


def daemon_config(workdir: Path, info: dict[str, Any], sections: dict[str, dict[str, Any]],
                  name: str = "rig") -> Path:
    """A rig config for the daemon against the rig of ``info``, with ``sections`` merged in.
    Its paths are absolute: the daemon resolves relative ones against the config file's
    directory, which is ``workdir`` itself (``demo-out/x/rig.sock`` would become
    ``demo-out/x/demo-out/x/rig.sock``)."""
    workdir = Path(workdir).resolve()
    doc: dict[str, dict[str, Any]] = {
        "transport": transport_section(info), "telemetry": {"path": str(workdir / f"{name}-runs")},
        "daemon": {"socket": str(socket_path(workdir, f"{name}.sock"))},
    }
    for key, table in sections.items():
        doc[key] = {**doc.get(key, {}), **table}
    return _write_toml(workdir / f"{name}.toml", doc)
