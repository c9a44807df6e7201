"""The daemon's live view: ``rtctl scope`` started as a child process on the run
directory (``[live]`` of the rig config).

The scope only reads the files the daemon writes, in a process of its own that places
itself off the loop's CPU: nothing the loop does waits on it, and it is not a part the
loop relies on, so its failure is an event, never a trip. It is started before the
daemon takes the wire and stopped at shutdown; its output goes to ``scope.log`` in the
run directory.
"""

from __future__ import annotations

import re
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

START_WAIT_S = 5.0     # how long start-up waits for the scope's address line
STOP_WAIT_S = 3.0
_URL = re.compile(r"(?:https?|wss?)://\S+")


class LiveView:
    """One ``python -m rtctl.scope`` child; :attr:`urls` once it said where it serves."""

    def __init__(self, run_dir: Path, live: Any, config_path: str | Path | None) -> None:
        self.log_path = run_dir / "scope.log"
        cmd = [sys.executable, "-m", "rtctl.scope", str(run_dir), "--host", live.host,
               "--port", str(live.http_port), "--foxglove-port", str(live.foxglove_port),
               "--rate", f"{live.rate_hz:g}", "--max-clients", str(live.max_clients)]
        if config_path is not None:
            cmd += ["--config", str(config_path)]
        self._log = open(self.log_path, "w")  # noqa: SIM115 - the child's output for the run
        self.proc = subprocess.Popen(cmd, stdout=self._log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                     start_new_session=True)  # a Ctrl-C at the daemon's terminal is the daemon's
        self.urls: list[str] = []

    def wait_started(self, timeout_s: float = START_WAIT_S) -> str | None:
        """None once the scope said where it serves; else why not (it exited, or is slow)."""
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            self.urls = _URL.findall(self._read_log())
            if self.urls:
                return None
            if self.proc.poll() is not None:
                return f"the live view exited at once (status {self.proc.returncode}): {self._last_line()}"
            time.sleep(0.05)
        return f"the live view said nothing within {timeout_s:g} s (see {self.log_path})"

    def status(self) -> dict[str, Any]:
        running = self.proc.poll() is None
        return {"pid": self.proc.pid, "running": running, "urls": self.urls,
                "exit_status": None if running else self.proc.returncode, "log": str(self.log_path)}

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(STOP_WAIT_S)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(STOP_WAIT_S)
        self._log.close()

    def _read_log(self) -> str:
        try:
            return self.log_path.read_text(errors="replace")
        except OSError:
            return ""

    def _last_line(self) -> str:
        lines = [line for line in self._read_log().splitlines() if line.strip()]
        return lines[-1][:300] if lines else "no output"
