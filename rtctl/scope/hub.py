"""Fan-out from the follower to the page's streams, never waiting on a client.

Each client has two bounded queues: samples (a slow client loses the oldest: it is
behind anyway, and the screen wants now) and control messages (the run, its status,
its events: never dropped for a client that keeps up; a client that falls a whole
control queue behind is disconnected, as it can no longer show the run truthfully).
:meth:`Hub.publish` only appends under a short lock; the client's own thread takes
what is queued and writes it. A client joining late gets the run, its status, the
last window of samples and the recent events first.

Messages are encoded once, as Server-Sent Events frames (``event: NAME`` +
``data: JSON``), and shared by every client.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from typing import Any

from ..jsonout import strict_dumps


def sse_frame(name: str, payload: Any) -> bytes:
    """One Server-Sent Events message: ``event: name`` and its strict-JSON data line."""
    return f"event: {name}\ndata: {strict_dumps(payload, separators=(',', ':'))}\n\n".encode()


class Client:
    """One stream's queues; :meth:`take` waits for something to send (or ``timeout``)."""

    def __init__(self, sample_frames: int, control_frames: int) -> None:
        self.samples: deque[bytes] = deque(maxlen=sample_frames)
        self.control: deque[bytes] = deque()
        self.control_limit = control_frames
        self.dropped_samples = 0   # sample frames this client lost, being slow
        self.overflowed = False    # the control queue overflowed: the stream is closed
        self.closed = False
        self.connected_at = time.monotonic()
        self._cond = threading.Condition()

    def offer(self, frame: bytes, control: bool) -> None:
        with self._cond:
            if self.closed:
                return
            if control:
                if len(self.control) >= self.control_limit:
                    self.overflowed = self.closed = True
                else:
                    self.control.append(frame)
            else:
                if len(self.samples) == self.samples.maxlen:
                    self.dropped_samples += 1
                self.samples.append(frame)
            self._cond.notify()

    def take(self, timeout: float) -> list[bytes] | None:
        """What is queued (control messages first), [] after ``timeout`` with nothing, None
        once closed."""
        with self._cond:
            if not (self.control or self.samples or self.closed):
                self._cond.wait(timeout)
            if self.closed:
                return None
            frames = list(self.control) + list(self.samples)
            self.control.clear()
            self.samples.clear()
            return frames

    def close(self) -> None:
        with self._cond:
            self.closed = True
            self._cond.notify()


class Hub:
    """The follower's output, kept for late joiners and queued to at most ``max_clients``."""

    def __init__(self, max_clients: int, *, history_samples: int = 1200, sample_frames: int = 100,
                 control_frames: int = 2000, events_kept: int = 500) -> None:
        if max_clients < 1:
            raise ValueError(f"max_clients must be at least 1, got {max_clients}")
        self.max_clients = max_clients
        self.sample_frames = sample_frames
        self.control_frames = control_frames
        self.clients: set[Client] = set()
        self.refused = 0
        self.served = 0
        self._lock = threading.Lock()
        self._run: bytes | None = None
        self._status: bytes | None = None
        self._history: deque[list[float]] = deque(maxlen=history_samples)  # the newest samples
        self._events: deque[bytes] = deque(maxlen=events_kept)
        self.status: dict[str, Any] = {"state": "waiting", "text": "waiting for the run"}

    def join(self) -> Client | None:
        """A new client with what it must see first queued; None when ``max_clients`` are
        connected already."""
        with self._lock:
            if len(self.clients) >= self.max_clients:
                self.refused += 1
                return None
            client = Client(self.sample_frames, max(self.control_frames, len(self._events) + 8))
            for frame in (self._run, self._status, *self._events):
                if frame is not None:
                    client.offer(frame, control=True)
            # the window's samples go in one control message: a late joiner sees them all
            if self._history:
                client.offer(sse_frame("samples", list(self._history)), control=True)
            self.clients.add(client)
            self.served += 1
            return client

    def leave(self, client: Client) -> None:
        client.close()
        with self._lock:
            self.clients.discard(client)

    def _send(self, frame: bytes, control: bool) -> None:
        with self._lock:
            clients = list(self.clients)
        for client in clients:
            client.offer(frame, control)

    def new_run(self, description: dict[str, Any]) -> None:
        """A run is followed: the clients clear their traces."""
        frame = sse_frame("run", description)
        with self._lock:
            self._run = frame
            self._history.clear()
            self._events.clear()
        self._send(frame, control=True)

    def set_status(self, state: str, text: str, **extra: Any) -> None:
        """waiting (no run yet), live (rows coming), idle (the run has no new rows: the loop
        does not cycle), ended (the daemon stopped the run)."""
        status = {"state": state, "text": text, **extra}
        if status == self.status:
            return
        frame = sse_frame("status", status)
        with self._lock:
            self.status = status
            self._status = frame
        self._send(frame, control=True)

    def samples(self, rows: list[list[float]]) -> None:
        frame = sse_frame("samples", rows)
        with self._lock:
            self._history.extend(rows)
        self._send(frame, control=False)

    def event(self, record: dict[str, Any]) -> None:
        frame = sse_frame("event", record)
        with self._lock:
            self._events.append(frame)
        self._send(frame, control=True)

    def close(self) -> None:
        with self._lock:
            clients = list(self.clients)
        for client in clients:
            client.close()

    def counts(self) -> dict[str, Any]:
        with self._lock:
            clients = list(self.clients)
        return {"clients": len(clients), "max_clients": self.max_clients, "served": self.served,
                "refused": self.refused, "dropped_samples": sum(c.dropped_samples for c in clients)}
