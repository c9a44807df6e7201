"""systemd's notify socket never stalls the loop: a reader that stops reading (systemd busy,
a harness done with READY=1) fills a datagram socket after a few messages (the kernel's
net.unix.max_dgram_qlen), and a blocking send then froze the loop's thread mid-run, the
motor left to the driver's watchdog. In this process, on python-can's virtual bus."""

from __future__ import annotations

import socket
import threading
import uuid

import can

import firmware_protocol as fp
from rtctl.config import config_from_mapping
from rtctl.responder import MinimalResponder
from rtctl.runtime.daemon import Daemon
from rtctl.runtime.link import CanLink
from tests.wall_clock import LOGIC_NOT_TIMING


def test_a_notify_socket_nobody_reads_does_not_stop_the_loop(tmp_path, monkeypatch):
    never_read = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    never_read.bind(str(tmp_path / "notify.sock"))
    monkeypatch.setenv("NOTIFY_SOCKET", str(tmp_path / "notify.sock"))
    monkeypatch.setenv("WATCHDOG_USEC", "2000")  # WATCHDOG=1 every millisecond: the queue is full at once
    channel = f"test-{uuid.uuid4().hex}"
    responder = MinimalResponder(can.Bus(interface="virtual", channel=channel), pend_counts=3)
    serving = responder.start_thread()
    cfg = config_from_mapping({"transport": {"interface": "virtual", "channel": channel},
                               "loop": {"rate_hz": 200.0, **LOGIC_NOT_TIMING},
                               "telemetry": {"path": str(tmp_path / "runs")},
                               "daemon": {"socket": str(tmp_path / "rtctl.sock")}})
    daemon = Daemon(cfg, say=lambda text: None,
                    link_factory=lambda t, n: CanLink(t, n, bus=can.Bus(interface="virtual", channel=channel)))
    result: dict = {}
    runner = threading.Thread(target=lambda: result.update(daemon.serve(autostart=True, duration_s=1.5,
                                                                        with_socket=False)), daemon=True)
    try:
        runner.start()
        runner.join(60.0)
        assert not runner.is_alive(), "the daemon's thread is stuck (in the notify socket?)"
    finally:
        responder.stop()
        serving.join(2.0)
        responder.bus.shutdown()
        never_read.close()
    assert result["counters"]["cycles"] >= 250  # 1.5 s at 200 Hz, cycled to the end
    assert daemon.notifier.dropped > 0  # the notifications that did not fit were dropped, not waited for
    assert responder.state != fp.DriverState.ENABLED
