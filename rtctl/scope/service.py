"""The scope as one object: the follower's thread feeding the page's hub and the Foxglove
channels, and the two servers.

The follower thread polls the run every ``poll_s`` (the daemon's writer appends every
50 ms), cuts the rows to ``rate`` samples a second, and hands each batch to the hub and
the Foxglove channels, neither of which waits on a client. Events go out as they are
read, every one. The status: ``waiting`` (no run), ``live``, ``idle`` (no new cycle for
``idle_s``: the loop is not cycling), ``ended`` (the daemon stopped the run).
"""

from __future__ import annotations

import threading
import time
from pathlib import Path
from typing import Any

from .follower import Event, RunEnded, RunFollower, RunStarted, Rows
from .hub import Hub
from .samples import Decimator, RunView

WINDOW_S = 10.0   # the page's time window
IDLE_S = 2.0


def _state_names(plant: str | None) -> list[str] | None:
    try:
        import plants

        return list(plants.get(str(plant)).state_names) if plant else None
    except (KeyError, ValueError, ImportError):
        return None


class ScopeService:
    """``start()`` binds both servers and starts following; ``stop()`` ends it all."""

    def __init__(self, run: str | Path, *, host: str = "127.0.0.1", port: int = 8080, foxglove_port: int = 8765,
                 rate: float = 100.0, max_clients: int = 4, poll_s: float = 0.05,
                 send_timeout_s: float = 5.0, plant: str | None = None) -> None:
        if not rate > 0:
            raise ValueError(f"--rate must be a positive number of samples per second, got {rate}")
        if max_clients < 1:
            raise ValueError(f"--max-clients must be at least 1, got {max_clients}")
        for name, value, low in (("--port", port, 0), ("--foxglove-port", foxglove_port, -1)):
            if not low <= value <= 65535:
                raise ValueError(f"{name} must be {low}..65535, got {value}")
        self.run_path = Path(run)
        self.host, self.port, self.foxglove_port = host, port, foxglove_port
        self.rate, self.max_clients, self.poll_s = rate, max_clients, poll_s
        self.send_timeout_s = send_timeout_s
        self.plant = plant  # the rig's plant when known before its run (Foxglove's schema names its states)
        self.hub = Hub(max_clients, history_samples=int(WINDOW_S * rate * 1.2) + 10)
        # attaching to a run in progress: its last window (at up to 4 kHz), not its whole history
        self.follower = RunFollower(self.run_path, backfill_rows=int(WINDOW_S * 4000))
        self.view: RunView | None = None
        self.foxglove: Any = None
        self.web: Any = None
        self.failure: str | None = None  # the follower thread's error, if it died
        self._decimator: Decimator | None = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._follow, name="rtctl-scope-follower", daemon=True)
        self._last_rows = 0.0
        self._last_cycle: int | None = None
        self._fault_seen = False
        self._has_event_log = False

    # -- life cycle ------------------------------------------------------------------------
    def start(self) -> None:
        from .web import start_web

        self.web, self._web_thread = start_web(self.host, self.port, self.hub, self.status, self.send_timeout_s)
        try:
            if self.foxglove_port >= 0:
                from .foxglove_out import FoxglovePublisher

                self.foxglove = FoxglovePublisher(self.host, self.foxglove_port, self.max_clients,
                                                  states=_state_names(self.plant))
        except BaseException:
            self.web.shutdown()
            self.web.server_close()
            raise
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=5)
        self.hub.close()
        if self.web is not None:
            self.web.shutdown()
            self.web.server_close()
        if self.foxglove is not None:
            self.foxglove.stop()

    @property
    def urls(self) -> dict[str, str]:
        host = f"[{self.host}]" if ":" in self.host else self.host
        out = {"scope": f"http://{host}:{self.web.server_address[1]}/"}
        if self.foxglove is not None:
            out["foxglove"] = f"ws://{host}:{self.foxglove.port}"
        return out

    def status(self) -> dict[str, Any]:
        out: dict[str, Any] = {**self.hub.status, "run": None if self.view is None else self.view.describe(self.rate),
                               "urls": self.urls}
        if self.foxglove is not None:
            out["foxglove"] = self.foxglove.counts()
        if self.failure:
            out["failure"] = self.failure
        return out

    # -- following -------------------------------------------------------------------------
    def _follow(self) -> None:
        try:
            while not self._stop.is_set():
                for update in self.follower.poll():
                    self._handle(update)
                self._update_status()
                self._stop.wait(self.poll_s)
        except Exception as exc:  # shown on the page and /status.json: the scope is only a reader
            self.failure = f"{type(exc).__name__}: {exc}"
            self.hub.set_status("failed", f"the scope stopped following: {self.failure}")

    def _handle(self, update: Any) -> None:
        if isinstance(update, RunStarted):
            self.view = RunView.from_meta(update.run, update.meta)
            self._decimator = None
            self._last_rows, self._last_cycle, self._fault_seen = time.monotonic(), None, False
            self._has_event_log = (update.run / "events.jsonl").exists()
            self.hub.new_run(self.view.describe(self.rate))
            if self.foxglove is not None:
                self.foxglove.new_run(self.view, update.meta)
        elif isinstance(update, Rows) and self.view is not None:
            if self._decimator is None:
                self._decimator = Decimator(self.view, update.columns, self.rate)
            samples = self._decimator.feed(update.data)
            self._last_rows = time.monotonic()
            self._last_cycle = int(update.data[-1, update.columns.index("cycle")])
            self._publish(samples)
        elif isinstance(update, Event):
            self._has_event_log = True
            self._fault_seen |= update.record.get("kind") == "fault"
            self.hub.event(update.record)
            if self.foxglove is not None:
                self.foxglove.event(update.record)
        elif isinstance(update, RunEnded):
            if self._decimator is not None:
                self._publish(self._decimator.final())  # the last cycle, whatever its number
            fault = update.fault
            if fault and not self._fault_seen:
                # no events.jsonl (an older daemon): the sidecar's fault, with its reason and cycle
                record = {"t_unix": None, "cycle": fault.get("cycle"), "kind": "fault",
                          "text": f"FAULT: {fault.get('reason')}", "reason": fault.get("reason")}
                self.hub.event(record)
                if self.foxglove is not None:
                    self.foxglove.event(record)
            reason = f" (FAULT: {fault.get('reason')})" if fault else ""
            self.hub.set_status("ended", f"run ended{reason}", cycle=self._last_cycle)

    def _publish(self, samples: Any) -> None:
        if len(samples):
            self.hub.samples(samples.tolist())
            if self.foxglove is not None and self._decimator is not None:
                self.foxglove.samples(samples, self._decimator.deadline_ns)

    def _update_status(self) -> None:
        if self.failure or self.follower.ended:
            return  # the status says so already
        if self.follower.run is None:
            self.hub.set_status("waiting", f"waiting for the run at {self.run_path}")
        elif time.monotonic() - self._last_rows > IDLE_S or self._last_cycle is None:
            self.hub.set_status("idle", "the loop is not cycling (no new cycle)", cycle=self._last_cycle)
        else:
            self.hub.set_status("live", "live", cycle=None)
