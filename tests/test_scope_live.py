"""The scope following a real daemon on the lockstep HIL bench: what a page's stream and a
Foxglove client receive is the telemetry the daemon wrote, cycle for cycle.

Also the clients' helpers the other scope tests use: the scope as its own process
(``python -m rtctl.scope``, as the daemon starts it), an SSE reader, a Foxglove client
(a websocket client on the protocol's wire format: subscribe, then binary message-data
frames)."""

from __future__ import annotations

import contextlib
import json
import math
import signal
import struct
import subprocess
import sys
import threading
import time
import urllib.request
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from tests.rig_runs import batch_run, daemon_sections, rig_doc


class ScopeProcess:
    """``python -m rtctl.scope RUN --port 0 --foxglove-port 0 ...``; its URLs from its line."""

    def __init__(self, run: Path, *args: str) -> None:
        self.proc = subprocess.Popen([sys.executable, "-m", "rtctl.scope", str(run), "--port", "0",
                                      "--foxglove-port", "0", *args],
                                     stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        line = self.proc.stdout.readline()
        if not line.startswith("scope: "):
            self.proc.kill()
            raise AssertionError(f"no URL line from the scope: {line!r} {self.proc.stderr.read()[-2000:]}")
        words = line.split()
        self.url = words[1]
        self.foxglove = words[3] if len(words) > 3 else None
        self.port = int(self.url.rstrip("/").rsplit(":", 1)[1])

    def status(self) -> dict[str, Any]:
        with urllib.request.urlopen(self.url + "status.json", timeout=10) as reply:
            return json.load(reply)

    def stop(self) -> tuple[int, str]:
        self.proc.send_signal(signal.SIGTERM)
        try:
            rc = self.proc.wait(timeout=15)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            rc = self.proc.wait()
        return rc, self.proc.stderr.read()


def _sse_messages(stream):
    """(event, data) of a Server-Sent Events stream, as they come."""
    name, data = None, []
    for raw in stream:
        line = raw.decode().rstrip("\n")
        if not line:
            if data:
                yield name or "message", "\n".join(data)
            name, data = None, []
        elif line.startswith("event: "):
            name = line[7:]
        elif line.startswith("data: "):
            data.append(line[6:])


class SseReader(threading.Thread):
    """Reads the page's stream until told to stop (or the stream ends), keeping every message."""

    def __init__(self, url: str) -> None:
        super().__init__(daemon=True)
        self.url = url
        self.runs: list[dict] = []
        self.samples: list[list] = []
        self.events: list[dict] = []
        self.statuses: list[dict] = []
        self.error: str | None = None
        self.opened = threading.Event()
        self.start()

    def run(self) -> None:
        try:
            with urllib.request.urlopen(self.url + "stream", timeout=30) as stream:
                self.opened.set()
                for name, data in _sse_messages(stream):
                    value = json.loads(data)
                    {"run": self.runs.append, "samples": self.samples.extend, "event": self.events.append,
                     "status": self.statuses.append}[name](value)
        except Exception as exc:  # noqa: BLE001 (kept for the test to report)
            self.error = f"{type(exc).__name__}: {exc}"
            self.opened.set()

    def wait_for(self, check, timeout_s: float = 60.0) -> None:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if check(self):
                return
            if self.error:
                raise AssertionError(f"the stream failed: {self.error}")
            time.sleep(0.02)
        raise AssertionError(f"not within {timeout_s} s; last status {self.statuses[-1:]}, "
                             f"{len(self.samples)} samples")


class FoxgloveClient(threading.Thread):
    """A Foxglove WebSocket client subscribed to every channel the server advertises."""

    def __init__(self, url: str, subprotocol: str = "foxglove.websocket.v1") -> None:
        super().__init__(daemon=True)
        from websockets.sync.client import connect

        self._exit = contextlib.ExitStack()
        self.ws = self._exit.enter_context(connect(url, subprotocols=[subprotocol], compression=None, max_size=None,
                                                   open_timeout=10))
        self.subprotocol = self.ws.subprotocol
        self.topics: dict[int, str] = {}     # subscription id -> topic
        self.schemas: dict[str, Any] = {}
        self.messages: dict[str, list[tuple[int, Any]]] = {}  # topic -> [(log time, message)]
        self.error: str | None = None
        self._stopping = threading.Event()
        self.start()

    def run(self) -> None:
        try:
            while not self._stopping.is_set():
                try:
                    message = self.ws.recv(timeout=0.2)
                except TimeoutError:
                    continue
                if isinstance(message, str):
                    self._control(json.loads(message))
                elif message[0] == 1:  # message data: opcode, subscription id, log time, payload
                    sub, log_time = struct.unpack_from("<IQ", message, 1)
                    topic = self.topics[sub]
                    self.messages.setdefault(topic, []).append((log_time, json.loads(message[13:])))
        except Exception as exc:  # noqa: BLE001
            if not self._stopping.is_set():
                self.error = f"{type(exc).__name__}: {exc}"

    def _control(self, message: dict) -> None:
        if message.get("op") == "advertise":
            subscriptions = []
            for channel in message["channels"]:
                sub = len(self.topics) + 1
                self.topics[sub] = channel["topic"]
                self.schemas[channel["topic"]] = json.loads(channel["schema"]) if channel.get("schema") else None
                subscriptions.append({"id": sub, "channelId": channel["id"]})
            self.ws.send(json.dumps({"op": "subscribe", "subscriptions": subscriptions}))

    def close(self) -> None:
        self._stopping.set()
        self.join(timeout=5)
        self._exit.close()


def same(a: Any, b: Any) -> bool:
    """Equal as numbers, a JSON null standing for the NaN written."""
    if a is None or b is None:
        return (a is None or (isinstance(a, float) and math.isnan(a))) and (b is None or math.isnan(b))
    return float(a) == float(b)


def sample_cycles(log: dict[str, np.ndarray], step: int) -> list[int]:
    """The cycles the scope sends of a whole run: every ``step``-th, the first, each whose
    mode differs from the cycle before, the last."""
    cycle, mode = log["cycle"].astype(int), log["mode"]
    take = (cycle % step == 0) | np.concatenate(([True], mode[1:] != mode[:-1]))
    take[-1] = True
    return [int(c) for c in cycle[take]]


def rows_by_cycle(log: dict[str, np.ndarray]) -> dict[int, int]:
    return {int(c): i for i, c in enumerate(log["cycle"])}


@pytest.mark.heavy
def test_the_page_stream_and_foxglove_carry_the_telemetry_of_a_daemon_run(tmp_path):
    runs = tmp_path / "rig-runs"  # where tests.rig_runs points the daemon's telemetry
    scope = ScopeProcess(runs / "latest", "--rate", "100")
    try:
        page = SseReader(scope.url)
        page.wait_for(lambda r: r.statuses and r.statuses[-1]["state"] == "waiting", 30)
        fox = FoxgloveClient(scope.foxglove)  # the protocol's old name, through the gate
        assert fox.subprotocol == "foxglove.websocket.v1"
        doc = rig_doc(lockstep=True, initial={"theta": 0.1})
        sections = daemon_sections(lockstep=True, reference={"kind": "square", "amplitude": 0.05, "period_s": 2.0,
                                                             "start_s": 1.0})
        summary, log, _ = batch_run(tmp_path, doc, sections, 6.0)
        page.wait_for(lambda r: r.statuses[-1]["state"] == "ended", 60)
        time.sleep(0.5)  # the last Foxglove frames in flight
        fox.close()
        rc, stderr = scope.stop()
    finally:
        if scope.proc.poll() is None:
            scope.proc.kill()
    assert rc == 0, stderr
    assert "off the loop's CPUs" in stderr
    run = Path(summary["files"]["npz"]).parent
    assert page.runs[-1]["plant"] == "cartpole" and page.runs[-1]["input_limit"] == 6.0
    assert Path(page.runs[-1]["run"]) == run.resolve()
    index = rows_by_cycle(log)
    fields = page.runs[-1]["fields"]
    at = {f: i for i, f in enumerate(fields)}

    # the page: every 10th cycle of the run (rate 100 of 1000 Hz), each change of mode and
    # the last cycle, each as written
    cycles = [int(s[at["cycle"]]) for s in page.samples]
    assert cycles == sample_cycles(log, 10)
    columns = {"x": "est_x", "theta": "est_theta", "x_dot": "est_x_dot", "theta_dot": "est_theta_dot",
               "ref": "ref", "force_cmd": "force_cmd", "mode": "mode", "lateness_us": "lateness_us",
               "sync_to_command_us": "sync_to_command_us"}
    for sample in page.samples:
        row = index[int(sample[at["cycle"]])]
        for field, column in columns.items():
            assert same(sample[at[field]], log[column][row]), (field, sample[at["cycle"]])
    assert {int(s[at["mode"]]) for s in page.samples} >= {3}  # it balanced: RUNNING was seen
    assert (np.array([s[at["ref"]] for s in page.samples]) != 0).any()  # the square wave was on

    # every event of events.jsonl, at once, in order
    written = [json.loads(line) for line in (run / "events.jsonl").read_text().splitlines() if line.strip()]
    assert written and page.events == written

    # Foxglove: the same values for the cycles it got, every event, the schema's fields
    assert fox.error is None, fox.error
    state = [m for _, m in fox.messages.get("/rtctl/state", [])]
    assert len(state) >= len(page.samples) // 2, (len(state), len(page.samples))
    assert set(fox.schemas["/rtctl/state"]["properties"]) >= {"x", "theta", "x_dot", "theta_dot", "ref",
                                                              "force_cmd", "force_limit", "mode", "lateness_us",
                                                              "sync_to_command_us", "cycle"}
    for message in state:
        row = index[message["cycle"]]
        for field, column in columns.items():
            assert same(message[field], log[column][row]), (field, message["cycle"])
        assert message["force_limit"] == 6.0
    assert [m for _, m in fox.messages.get("/rtctl/events", [])] == written
