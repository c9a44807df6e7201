"""The wall-clock rig after a stall: every queued host message goes through the driver in
order, and only the newest queued SYNC is answered (the host discards older SENSORs as late)."""

from __future__ import annotations

from collections import deque

from firmware_protocol import Command, Sensor, Sync
from hil.config import config_from_mapping
from hil.rig import Rig
from hil.server import RigServer


class QueuedEndpoint:
    """Hands out what was queued, as a socket with a backlog would; records what is sent."""

    def __init__(self, queued: list) -> None:
        self.queued = deque(queued)
        self.sent: list = []

    def recv(self, timeout_s: float):
        return self.queued.popleft() if self.queued else None

    def send(self, msg, decision=None) -> None:
        self.sent.append(msg)


def _serve(queued: list) -> tuple[RigServer, QueuedEndpoint]:
    rig = Rig(config_from_mapping({"rig": {"plant": "cartpole", "initial": {"theta": 0.0}}}))
    endpoint = QueuedEndpoint(queued)
    server = RigServer(rig, endpoint)
    server.run(duration_s=0.05)
    return server, endpoint


def test_a_backlog_of_syncs_is_answered_once_with_the_newest():
    server, endpoint = _serve([Sync(cycle=1), Command(cycle=1, force=0.0), Sync(cycle=2), Sync(cycle=3)])
    sensors = [msg.cycle for msg in endpoint.sent if isinstance(msg, Sensor)]
    assert sensors == [3]
    assert server.stats.superseded_sensors == 2
    assert server.rig.firmware.counters["sync"] == 3  # the driver saw every SYNC, in order
    assert server.rig.truth_arrays()["sync_cycle"].tolist() == [1, 2, 3]


def test_syncs_that_come_one_at_a_time_are_each_answered():
    rig = Rig(config_from_mapping({"rig": {"plant": "cartpole", "initial": {"theta": 0.0}}}))
    sent: list = []

    class OneAtATime:
        def __init__(self) -> None:
            self.next = 1

        def recv(self, timeout_s: float):
            if self.next > 3 or timeout_s == 0.0:  # nothing waits behind a SYNC
                return None
            self.next += 1
            return Sync(cycle=self.next - 1)

        def send(self, msg, decision=None) -> None:
            sent.append(msg)

    server = RigServer(rig, OneAtATime())
    server.run(duration_s=0.05)
    assert [msg.cycle for msg in sent if isinstance(msg, Sensor)] == [1, 2, 3]
    assert server.stats.superseded_sensors == 0
