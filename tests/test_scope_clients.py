"""Clients that misbehave: a stuck one (connects, never reads) and a vanished one (gone
without a word) change no figure of the loop and do not stop another client's stream;
clients beyond --max-clients are refused with a clear answer."""

from __future__ import annotations

import socket
import struct
import threading
import time
import urllib.error
import urllib.request
from pathlib import Path

import numpy as np
import pytest

from rtctl.runtime.telemetry import STEM, TelemetryRing, TelemetryWriter, columns_for, new_run_dir
from rtctl.scope.service import ScopeService
from tests.rig_runs import batch_run, control_columns, daemon_sections, rig_doc
from tests.test_scope_live import FoxgloveClient, ScopeProcess, SseReader, sample_cycles


def stuck_stream(port: int) -> socket.socket:
    """Asks for the page's stream, then never reads (a receive buffer of a few KiB)."""
    s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 2048)
    s.connect(("127.0.0.1", port))
    s.sendall(b"GET /stream HTTP/1.1\r\nHost: scope\r\n\r\n")
    return s


def vanish(port: int) -> None:
    """Opens the stream, reads its start, and is gone: a reset, no close handshake."""
    s = socket.create_connection(("127.0.0.1", port))
    s.sendall(b"GET /stream HTTP/1.1\r\nHost: scope\r\n\r\n")
    assert s.recv(64).startswith(b"HTTP/1.1 200")
    s.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
    s.close()


def stream_refusal(url: str) -> tuple[int, str]:
    try:
        with urllib.request.urlopen(url + "stream", timeout=10) as reply:
            return reply.status, ""
    except urllib.error.HTTPError as exc:
        return exc.code, exc.read().decode()


def wait_until(check, timeout_s: float = 30.0, what: str = "") -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if check():
            return
        time.sleep(0.05)
    raise AssertionError(f"not within {timeout_s} s: {what}")


@pytest.mark.heavy
def test_stuck_and_vanished_clients_change_no_figure_of_the_loop(tmp_path):
    doc = rig_doc(lockstep=True, initial={"theta": 0.1},
                  faults={"seed": 3, "tx_loss_rate": 0.01})
    sections = daemon_sections(lockstep=True, reference={"kind": "square", "amplitude": 0.05, "period_s": 2.0,
                                                         "start_s": 1.0})
    alone, log_alone, _ = batch_run(tmp_path / "alone", doc, sections, 5.0)

    watched = tmp_path / "watched"
    scope = ScopeProcess(watched / "rig-runs" / "latest", "--max-clients", "2")
    clients = []
    try:
        vanish(scope.port)
        wait_until(lambda: scope.status()["clients"] == 0, 15, "the vanished client dropped")
        page = SseReader(scope.url)
        page.opened.wait(10)
        stuck = stuck_stream(scope.port)
        clients.append(stuck)
        wait_until(lambda: scope.status()["clients"] == 2, 15, "two streams")
        code, text = stream_refusal(scope.url)
        assert code == 503 and "2 live streams already (--max-clients 2)" in text
        fox = FoxgloveClient(scope.foxglove, "foxglove.sdk.v1")
        stuck_fox = FoxgloveClient(scope.foxglove)
        stuck_fox._stopping.set()  # its thread ends: nothing reads its socket from here on
        from websockets.exceptions import InvalidStatus

        with pytest.raises(InvalidStatus) as refused:
            FoxgloveClient(scope.foxglove)
        assert refused.value.response.status_code == 503
        assert b"--max-clients 2" in refused.value.response.body

        watched_summary, log_watched, _ = batch_run(watched, doc, sections, 5.0)
        page.wait_for(lambda r: r.statuses[-1]["state"] == "ended", 60)
        time.sleep(0.3)
        fox.close()
        status = scope.status()
    finally:
        for s in clients:
            s.close()
        rc, stderr = scope.stop()
    assert rc == 0, stderr

    # the loop's figures: bit for bit those of the run nobody watched
    a, b = control_columns(log_alone), control_columns(log_watched)
    assert a.keys() == b.keys()
    for name in a:
        assert np.array_equal(a[name], b[name], equal_nan=True), name
    for counter in ("overruns", "sensors_missing", "sensors_late", "estimator_pushes"):
        assert alone["counters"].get(counter) == watched_summary["counters"].get(counter), counter
    assert np.count_nonzero(log_watched["overrun"]) == 0

    # the other clients' streams went on to the run's end
    at = {f: i for i, f in enumerate(page.runs[-1]["fields"])}
    assert [int(s[at["cycle"]]) for s in page.samples] == sample_cycles(log_watched, 10)
    assert fox.error is None and "/rtctl/state" in fox.messages, (fox.topics, fox.controls)
    assert fox.messages["/rtctl/state"][-1][1]["cycle"] >= int(log_watched["cycle"][-1]) - 10
    assert status["foxglove"]["refused"] == 1 and status["refused"] == 1


def _synthetic_run(root: Path, stop: threading.Event) -> threading.Thread:
    """A run written fast (20 kHz of rows) until ``stop``."""
    run = new_run_dir(root)
    columns = columns_for(("x", "theta", "x_dot", "theta_dot"), 1)
    ring = TelemetryRing(columns, 1 << 16)
    writer = TelemetryWriter(ring, run / STEM, flush_s=0.01,
                             meta={"plant": "cartpole", "rate_hz": 1000.0, "controller": "backstepping"})
    writer.start()

    def produce() -> None:
        k = 0
        while not stop.is_set():
            for _ in range(200):
                row = ring.row()
                row[:] = k * 1e-3
                row[ring.index["cycle"]] = k
                ring.commit()
                k += 1
            time.sleep(0.01)
        writer.stop()

    thread = threading.Thread(target=produce, daemon=True)
    thread.start()
    return thread


def test_a_stuck_stream_is_dropped_and_the_others_never_wait(tmp_path):
    stop = threading.Event()
    producer = _synthetic_run(tmp_path / "runs", stop)
    service = ScopeService(tmp_path / "runs" / "latest", port=0, foxglove_port=-1, rate=1000.0, max_clients=3,
                           send_timeout_s=0.5)
    service.start()
    port = service.web.server_address[1]
    url = f"http://127.0.0.1:{port}/"
    stuck = stuck_stream(port)
    try:
        page = SseReader(url)
        wait_until(lambda: service.hub.counts()["clients"] == 2, 10, "two streams")
        # the stuck client's queue overflows (it loses its oldest samples), then its write
        # times out and it is dropped; the reader's stream goes on throughout
        wait_until(lambda: service.hub.counts()["clients"] == 1, 30, "the stuck client dropped")
        at_drop = len(page.samples)
        page.wait_for(lambda r: len(r.samples) > at_drop + 2000, 30)
        cycles = np.array([s[0] for s in page.samples])
        assert np.all(np.diff(cycles) == 1)  # the reader lost nothing (rate = the run's rate)
        assert service.hub.counts()["served"] == 2
    finally:
        stop.set()
        producer.join(10)
        stuck.close()
        service.stop()
