"""The rig on the wire, paced to wall-clock time.

One thread, one loop. With ``rig.clock = "lockstep"`` rig time is the host's: each
SYNC advances the plant by exactly one control period before the SENSOR is latched,
and nothing else moves it (a stall of either process changes nothing the rig
computes; injected latencies are in rig time too), so a run is a function of the
seed and the host's frames. Otherwise rig time follows the wall clock from the moment the rig
is ready: before anything is handled the plant is integrated up to "now"
(``floor(elapsed / h)`` internal steps), so a SYNC latches the encoders at
the internal step it arrived in and the plant steps on its own clock, not on
the controller's. Without bus traffic the loop still wakes at least every
``pace_chunk_ms`` (and at every scheduled rig event), so the plant, the
watchdog and the heartbeats keep running when no controller is connected.

Outgoing frames pass the fault injector: dropped, duplicated, held back
behind the next frame, corrupted (serial) or delayed; delayed frames wait in
a heap ordered by their due time.
"""

from __future__ import annotations

import heapq
import itertools
import resource
import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from firmware_protocol import Message, Sensor, Sync

from .faults import TxDecision
from .rig import Rig
from .transport import Endpoint

_TURNAROUND_RING = 1 << 17  # SYNC -> SENSOR turnaround samples kept (the most recent ones)


@dataclass
class RunStats:
    """Wall-clock figures of one run (the rig's own figures are in Rig.summary)."""

    wall_s: float = 0.0
    cpu_s: float = 0.0
    catch_up_max_steps: int = 0  # most steps integrated at once to catch up with the wall clock
    loop_wakeups: int = 0
    turnaround_ns: np.ndarray = field(default_factory=lambda: np.zeros(_TURNAROUND_RING, dtype=np.int64))
    turnarounds: int = 0
    stop_reason: str = ""

    def add_turnaround(self, ns: int) -> None:
        self.turnaround_ns[self.turnarounds % _TURNAROUND_RING] = ns
        self.turnarounds += 1

    def as_dict(self, rig_time_s: float) -> dict:
        kept = self.turnaround_ns[: min(self.turnarounds, _TURNAROUND_RING)]
        out = {
            "wall_s": self.wall_s, "cpu_s": self.cpu_s,
            "cpu_percent_of_one_core": 100.0 * self.cpu_s / self.wall_s if self.wall_s > 0 else 0.0,
            "real_time_factor": rig_time_s / self.wall_s if self.wall_s > 0 else 0.0,
            "catch_up_max_steps": self.catch_up_max_steps, "loop_wakeups": self.loop_wakeups,
            "stop_reason": self.stop_reason,
        }
        if len(kept):
            out["sync_turnaround_median_us"] = float(np.median(kept) / 1e3)
            out["sync_turnaround_p99_us"] = float(np.percentile(kept, 99) / 1e3)
        return out


def _cpu_seconds() -> float:
    usage = resource.getrusage(resource.RUSAGE_SELF)
    return usage.ru_utime + usage.ru_stime


class RigServer:
    """Runs a :class:`Rig` against an :class:`Endpoint` in real time."""

    def __init__(self, rig: Rig, endpoint: Endpoint, clock: Callable[[], int] = time.monotonic_ns) -> None:
        self.rig = rig
        self.endpoint = endpoint
        self.clock = clock
        self.stats = RunStats()
        self.injector = rig.injector
        self._h_ns = rig.h * 1e9
        self._chunk_ns = int(rig.config.rig.pace_chunk_ms * 1e6)
        self._delayed: list[tuple[int, int, Message, TxDecision]] = []
        self._order = itertools.count()
        self._held: tuple[Message, TxDecision] | None = None  # a frame held back behind the next (reordering)
        self._t0 = 0

    # -- time ---------------------------------------------------------------------------
    def _catch_up(self, now: int) -> None:
        target = int((now - self._t0) // self._h_ns)
        behind = target - self.rig.step
        if behind > self.stats.catch_up_max_steps:
            self.stats.catch_up_max_steps = behind
        self.rig.advance_to(target)

    def _next_wake(self, now: int) -> int:
        wake = now + self._chunk_ns
        event = self.rig.next_event_step()
        if event is not None:
            wake = min(wake, self._t0 + int(event * self._h_ns))
        if self._delayed:
            wake = min(wake, self._delayed[0][0])
        return wake

    # -- sending ------------------------------------------------------------------------
    def _emit(self, msg: Message, decision: TxDecision | None) -> None:
        self.endpoint.send(msg, decision)
        if decision is not None and decision.duplicate:
            self.endpoint.send(msg, decision)

    def _transmit(self, msg: Message, decision: TxDecision | None) -> None:
        """Send a frame whose injected latency has passed, or hold it back behind the next one.

        Reordering acts here, in transmit order, after the latency: held before the delay,
        a frame skipped its latency and, after a stall had queued many frames, overtook all
        of them (one injected reordering made ~20 frames late)."""
        if decision is not None and decision.reorder and self._held is None:
            self._held = (msg, decision)
            return
        self._emit(msg, decision)
        if self._held is not None:
            held, self._held = self._held, None
            self._emit(*held)  # the frame held back goes right behind the one that overtook it

    def _queue(self, messages: list[Message], now: int, lockstep: bool = False) -> None:
        for msg in messages:
            if not self.injector.active:
                self.endpoint.send(msg)
                continue
            decision = self.injector.tx(type(msg).DBC_NAME)
            if decision.drop:
                continue
            # In lockstep rig time moves only with SYNCs: a delayed answer to HELLO or CONTROL
            # (or a heartbeat) would wait for the next SYNC, or for ever before the first.
            # Injected latency there is a SENSOR's, counted in SYNC periods.
            if decision.delay_s > 0 and (not lockstep or isinstance(msg, Sensor)):
                due = now + int(decision.delay_s * 1e9)
                heapq.heappush(self._delayed, (due, next(self._order), msg, decision))
            else:
                self._transmit(msg, decision)

    def _flush_delayed(self, now: int) -> None:
        while self._delayed and self._delayed[0][0] <= now:
            _, _, msg, decision = heapq.heappop(self._delayed)
            self._transmit(msg, decision)

    # -- the loop -----------------------------------------------------------------------
    def run(self, duration_s: float | None = None, should_stop: Callable[[], bool] = lambda: False,
            idle_exit_s: float | None = None, on_ready: Callable[[], None] | None = None,
            should_release: Callable[[], bool] = lambda: False) -> RunStats:
        """Serve until ``duration_s`` of wall time, ``should_stop()``, or ``idle_exit_s`` without host frames;
        ``should_release()`` (a SIGUSR1) lets go of a held plant."""
        if self.rig.config.rig.clock == "lockstep":
            return self._run_lockstep(duration_s, should_stop, idle_exit_s, on_ready, should_release)
        rig, endpoint, clock = self.rig, self.endpoint, self.clock
        self._t0 = clock()
        cpu0 = _cpu_seconds()
        end = None if duration_s is None else self._t0 + int(duration_s * 1e9)
        idle_ns = None if idle_exit_s is None else int(idle_exit_s * 1e9)
        last_host = self._t0
        rig.boot()
        self._queue(rig.drain(), self._t0)
        if on_ready is not None:
            on_ready()
        while True:
            now = clock()
            reason = self._end_reason(now, end, idle_ns, last_host, should_stop)
            if reason:
                self.stats.stop_reason = reason
                break
            if should_release():
                rig.release("signal")
            self._catch_up(now)
            self._queue(rig.drain(), now)
            self._flush_delayed(now)
            wake = self._next_wake(now)
            if end is not None:
                wake = min(wake, end)
            self.stats.loop_wakeups += 1
            msg = endpoint.recv((wake - clock()) / 1e9)
            if msg is None:
                continue
            arrived = clock()
            last_host = arrived
            if self.injector.rx_lost(type(msg).DBC_NAME):
                continue
            self._catch_up(arrived)
            rig.handle(msg)
            replies = rig.drain()
            self._queue(replies, arrived)
            if replies and isinstance(replies[-1], Sensor):
                self.stats.add_turnaround(clock() - arrived)
        return self._finish(cpu0)

    @staticmethod
    def _end_reason(now: int, end: int | None, idle_ns: int | None, last_host: int,
                    should_stop: Callable[[], bool]) -> str:
        """Why the run ends now ("" if it goes on): a signal, the duration, or no host."""
        if should_stop():
            return "signal"
        if end is not None and now >= end:
            return "duration"
        if idle_ns is not None and now - last_host >= idle_ns:
            return "idle"
        return ""

    def _finish(self, cpu0: float) -> RunStats:
        self.stats.wall_s = (self.clock() - self._t0) / 1e9
        self.stats.cpu_s = _cpu_seconds() - cpu0
        # Frames still waiting for their injected latency are sent now rather than lost silently.
        self._flush_delayed(1 << 62)
        if self._held is not None:
            self._emit(*self._held)
            self._held = None
        return self.stats

    def _run_lockstep(self, duration_s: float | None, should_stop: Callable[[], bool], idle_exit_s: float | None,
                      on_ready: Callable[[], None] | None, should_release: Callable[[], bool]) -> RunStats:
        """Rig time advances one control period per SYNC; the wall clock only ends the run."""
        rig, endpoint, clock = self.rig, self.endpoint, self.clock
        self._t0 = clock()
        cpu0 = _cpu_seconds()
        end = None if duration_s is None else self._t0 + int(duration_s * 1e9)
        idle_ns = None if idle_exit_s is None else int(idle_exit_s * 1e9)
        steps_per_sync = int(round(rig.config.rig.internal_hz / rig.config.rig.lockstep_rate_hz))
        syncs = 0
        last_host = self._t0
        rig.boot()
        self._queue(rig.drain(), 0, lockstep=True)
        if on_ready is not None:
            on_ready()
        while True:
            now = clock()
            reason = self._end_reason(now, end, idle_ns, last_host, should_stop)
            if reason:
                self.stats.stop_reason = reason
                break
            if should_release():
                rig.release("signal")
            self.stats.loop_wakeups += 1
            msg = endpoint.recv(0.05 if end is None else max(0.0, min(0.05, (end - now) / 1e9)))
            if msg is None:
                continue
            arrived = clock()
            last_host = arrived
            if self.injector.rx_lost(type(msg).DBC_NAME):
                continue
            if isinstance(msg, Sync):
                if syncs:
                    rig.advance_to(rig.step + steps_per_sync)
                syncs += 1
                rig_ns = int(round(rig.t * 1e9))
                self._queue(rig.drain(), rig_ns, lockstep=True)  # heartbeats due on the way
                self._flush_delayed(rig_ns)                      # SENSORs whose latency has passed in rig time
            rig.handle(msg)
            replies = rig.drain()
            self._queue(replies, int(round(rig.t * 1e9)), lockstep=True)
            if replies and isinstance(replies[-1], Sensor):
                self.stats.add_turnaround(clock() - arrived)
        return self._finish(cpu0)
