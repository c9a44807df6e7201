"""The live Foxglove WebSocket: ``/rtctl/state`` and ``/rtctl/events`` through foxglove-sdk.

``/rtctl/state``, one JSON message a sample (the scope's rate), schema'd: ``cycle``,
``t`` (cycling time, s), the plant's states (``x``, ``theta``, ``x_dot``, ``theta_dot``
for the cart-pole), ``ref``, ``force_cmd``, ``force_limit`` (the clamp), ``mode`` and
``mode_name``, ``lateness_us`` (and ``lateness_max_us`` over the cycles the sample
stands for), ``sync_to_command_us``, ``overruns`` and ``missed_sensors`` over them.
``/rtctl/events``: every event of ``events.jsonl`` as written, at once.

``Channel.log`` never waits on a client: the SDK queues ``message_backlog_size``
messages per client and drops a slow one's oldest (measured with a client that
subscribes and never reads: 200,000 logs in 0.35 s, memory flat; docs/live-view.md).
The SDK listens on loopback only; :class:`~rtctl.scope.foxglove_gate.FoxgloveGate`
is the public port, bounding the clients. A message's log time is the cycle's wall
time when the run gives ``start_unix_ns`` (the sidecar, or the ``clock`` event of each
arming), else the time it was read.
"""

from __future__ import annotations

import math
import time
from typing import Any

import numpy as np

from ..jsonout import strict_dumps
from .foxglove_gate import FoxgloveGate
from .samples import MODE_NAMES, RunView

STATE_TOPIC = "/rtctl/state"
EVENTS_TOPIC = "/rtctl/events"
BACKLOG_MESSAGES = 256  # per client: 2.5 s of samples at 100/s

_NUMBER = {"type": ["number", "null"]}


def state_schema(states: list[str] | None) -> dict[str, Any]:
    """The JSON schema of ``/rtctl/state``: the plant's states by name when known (the
    cart-pole's x, theta, x_dot, theta_dot), any other plant's as further numbers."""
    props: dict[str, Any] = {"cycle": {"type": "integer", "description": "control cycle k"},
                             "t": {**_NUMBER, "description": "cycling time, cycle / rate (s)"}}
    for name in states or []:
        props[name] = {**_NUMBER, "description": "the loop's estimate (the plant's unit)"}
    props.update({
        "ref": {**_NUMBER, "description": "the set point of the actuated coordinate"},
        "force_cmd": {**_NUMBER, "description": "the force sent, clamped (N or N m)"},
        "force_limit": {**_NUMBER, "description": "the clamp: |force_cmd| <= force_limit"},
        "mode": {"type": "integer", "description": "rtctl.runtime.modes.Mode"},
        "mode_name": {"type": "string", "enum": sorted(MODE_NAMES.values())},
        "lateness_us": {**_NUMBER, "description": "wake-up minus deadline of this cycle (us; null in lockstep)"},
        "lateness_max_us": {**_NUMBER, "description": "the largest lateness of the cycles since the last sample"},
        "sync_to_command_us": {**_NUMBER, "description": "SYNC to COMMAND (us)"},
        "overruns": {"type": "integer", "description": "overran cycles since the last sample"},
        "missed_sensors": {"type": "integer", "description": "cycles without a SENSOR since the last sample"},
    })
    return {"type": "object", "title": "rtctl state", "properties": props,
            "additionalProperties": {**_NUMBER, "description": "a state of the run's plant, by name"}}


EVENT_SCHEMA: dict[str, Any] = {
    "type": "object", "title": "rtctl event (events.jsonl)",
    "properties": {"t_unix": _NUMBER, "cycle": {"type": ["integer", "null"]},
                   "kind": {"type": "string", "description": "note, mode, fault, command, signal, clock, ..."},
                   "text": {"type": "string"}, "from": {"type": "string"}, "to": {"type": "string"},
                   "reason": {"type": "string"}, "cmd": {"type": "string"}, "ok": {"type": "boolean"},
                   "reply": {"type": "string"}},
}


def _number(value: float) -> float | None:
    return float(value) if math.isfinite(value) else None


class FoxglovePublisher:
    """The SDK's server and the gate in front of it; :meth:`new_run`, :meth:`samples`,
    :meth:`event` from the follower's thread."""

    def __init__(self, host: str, port: int, max_clients: int, backlog: int = BACKLOG_MESSAGES,
                 states: list[str] | None = None) -> None:
        import foxglove

        self._foxglove = foxglove
        self.context = foxglove.Context()  # our channels reach our server only
        self.server = foxglove.start_server(name="rtctl scope", host="127.0.0.1", port=0, context=self.context,
                                            message_backlog_size=backlog)
        self.gate = FoxgloveGate(host, port, self.server.port, max_clients)
        try:
            self.gate.start()
        except BaseException:
            self.server.stop()
            raise
        self.events = foxglove.Channel(EVENTS_TOPIC, schema=EVENT_SCHEMA, message_encoding="json",
                                       context=self.context)
        # both channels exist before any client connects and live as long as the scope: a
        # channel advertised to a connected client can be unknown to the SDK's server for a
        # moment, and a client that subscribes in that moment gets nothing, ever ("attempted
        # to subscribe to unknown channel", seen under load)
        self.state = foxglove.Channel(STATE_TOPIC, schema=state_schema(states or ["x", "theta", "x_dot", "theta_dot"]),
                                      message_encoding="json", context=self.context)
        self._view: RunView | None = None
        self._start_unix_ns: int | None = None
        self._fields: list[str] = []
        self.published = 0

    @property
    def port(self) -> int:
        return self.gate.port

    def new_run(self, view: RunView, meta: dict[str, Any]) -> None:
        """A run is followed (its states go out by name whatever the plant: the schema
        allows them)."""
        self._view = view
        self._fields = view.fields()
        start = meta.get("start_unix_ns")
        self._start_unix_ns = int(start) if isinstance(start, (int, float)) and math.isfinite(start) else None

    def samples(self, samples: np.ndarray, deadline_ns: np.ndarray | None = None) -> None:
        """Each sample as one message (``deadline_ns``: the sampled rows' deadlines, for the
        log time)."""
        view = self._view
        if view is None or self.state is None:
            return
        at = {name: i for i, name in enumerate(self._fields)}
        now = time.time_ns()
        for n, row in enumerate(samples):
            mode = int(row[at["mode"]]) if math.isfinite(row[at["mode"]]) else -1
            message: dict[str, Any] = {"cycle": int(row[at["cycle"]]), "t": _number(row[at["t"]])}
            for name in view.states:
                message[name] = _number(row[at[name]])
            message.update(
                ref=_number(row[at["ref"]]), force_cmd=_number(row[at["force_cmd"]]), force_limit=view.input_limit,
                mode=mode, mode_name=MODE_NAMES.get(mode, "?"), lateness_us=_number(row[at["lateness_us"]]),
                lateness_max_us=_number(row[at["lateness_max_us"]]),
                sync_to_command_us=_number(row[at["sync_to_command_us"]]),
                overruns=int(row[at["overruns"]]), missed_sensors=int(row[at["missed_sensors"]]))
            log_time = now
            if self._start_unix_ns is not None and deadline_ns is not None and math.isfinite(deadline_ns[n]):
                log_time = self._start_unix_ns + int(deadline_ns[n])
            self.state.log(strict_dumps(message).encode(), log_time=log_time)
            self.published += 1

    def event(self, record: dict[str, Any]) -> None:
        start = record.get("start_unix_ns")
        if record.get("kind") == "clock" and isinstance(start, int):
            self._start_unix_ns = start  # the deadline clock restarted (an arming): wall time of the cycles on
        t = record.get("t_unix")
        log_time = int(t * 1e9) if isinstance(t, (int, float)) and math.isfinite(t) else time.time_ns()
        self.events.log(strict_dumps(record).encode(), log_time=log_time)

    def counts(self) -> dict[str, Any]:
        return {**self.gate.counts(), "published": self.published}

    def stop(self) -> None:
        self.gate.stop()
        self.server.stop()
