"""The scope page in a real headless browser (Debian's chromium, driven over the DevTools
protocol) while a run is being written: the readout against the telemetry, a screenshot.

The run is the lockstep HIL's own telemetry, replayed at the wall clock's pace into a new
run directory by the daemon's telemetry writer (so the page sees a run grow as it would on
the rig, with its modes, events and the fault): the daemon's lockstep bench runs many
times faster than real time, too fast to watch."""

from __future__ import annotations

import base64
import contextlib
import json
import shutil
import subprocess
import threading
import time
import urllib.request
from pathlib import Path
from typing import Any

import numpy as np
import pytest

CHROMIUM = "/usr/bin/chromium"
SCREENSHOT_COPY = Path("/tmp/rtctl-scope-screenshot.png")


class Browser:
    """Headless chromium and one page, over the DevTools protocol (a websocket)."""

    def __init__(self, workdir: Path, width: int = 1400, height: int = 900) -> None:
        from websockets.sync.client import connect

        self.profile = workdir / "chromium-profile"
        shutil.rmtree(self.profile, ignore_errors=True)  # a stale DevToolsActivePort would be read
        self.proc = subprocess.Popen(
            [CHROMIUM, "--headless=new", "--no-sandbox", "--disable-gpu", f"--window-size={width},{height}",
             "--remote-debugging-port=0", f"--user-data-dir={self.profile}", "--no-first-run",
             "--hide-scrollbars", "about:blank"],
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        port_file = self.profile / "DevToolsActivePort"
        deadline = time.monotonic() + 60
        while not (port_file.exists() and port_file.read_text().count("\n") >= 1):
            if self.proc.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError(f"chromium did not start (exit {self.proc.poll()})")
            time.sleep(0.05)
        port = int(port_file.read_text().splitlines()[0])
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/json/list", timeout=10) as reply:
            page = next(t for t in json.load(reply) if t["type"] == "page")
        self._exit = contextlib.ExitStack()
        self.ws = self._exit.enter_context(connect(page["webSocketDebuggerUrl"], max_size=None, open_timeout=10))
        self._id = 0

    def call(self, method: str, **params: Any) -> dict[str, Any]:
        self._id += 1
        self.ws.send(json.dumps({"id": self._id, "method": method, "params": params}))
        while True:
            reply = json.loads(self.ws.recv(timeout=30))
            if reply.get("id") == self._id:
                if "error" in reply:
                    raise RuntimeError(f"{method}: {reply['error']}")
                return reply.get("result", {})

    def evaluate(self, expression: str) -> Any:
        result = self.call("Runtime.evaluate", expression=expression, returnByValue=True)
        if "exceptionDetails" in result:
            raise RuntimeError(f"{expression}: {result['exceptionDetails']}")
        return result["result"].get("value")

    def screenshot(self, path: Path) -> Path:
        path.write_bytes(base64.b64decode(self.call("Page.captureScreenshot", format="png")["data"]))
        return path

    def close(self) -> None:
        try:
            self._exit.close()
        finally:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()


def _record_run(workdir: Path) -> tuple[Path, dict[str, np.ndarray]]:
    """A lockstep HIL run: caught, a square wave, an impulse it rides, then one no 6 N can
    catch (the angle leaves the window: FAULT)."""
    from tests.rig_runs import batch_run, daemon_sections, rig_doc

    doc = rig_doc(lockstep=True, initial={"theta": 0.1},
                  scenario=[{"kind": "impulse", "at_s": 3.5, "delta_rate": 0.3},
                            {"kind": "impulse", "at_s": 7.0, "delta_rate": 4.0}])
    sections = daemon_sections(lockstep=True, reference={"kind": "square", "amplitude": 0.1, "period_s": 4.0,
                                                         "start_s": 1.0})
    summary, log, _ = batch_run(workdir, doc, sections, 9.0)
    assert summary["fault"] is not None  # the second impulse tripped it
    return Path(summary["files"]["npz"]).parent, log


class Replay(threading.Thread):
    """The recorded run written again, into a new run directory, at the wall clock's pace:
    the daemon's telemetry writer for the rows, events.jsonl at their cycles, summary.json
    at the end."""

    def __init__(self, recorded: Path, log: dict[str, np.ndarray], root: Path) -> None:
        super().__init__(daemon=True)
        from rtctl.runtime.telemetry import STEM, TelemetryRing, TelemetryWriter, new_run_dir

        sidecar = json.loads((recorded / "telemetry.json").read_text())
        self.columns = tuple(sidecar["columns"])
        self.rows = np.column_stack([log[c] for c in self.columns])
        self.rate = float(sidecar["rate_hz"])
        self.events = [json.loads(line) for line in (recorded / "events.jsonl").read_text().splitlines() if line]
        self.fault = sidecar.get("fault")
        meta = {k: sidecar[k] for k in ("plant", "rate_hz", "controller", "input_limit", "travel_soft_limit",
                                        "angle_window_rad")}
        self.run_dir = new_run_dir(root)
        self.ring = TelemetryRing(self.columns, 1 << 16)
        self.writer = TelemetryWriter(self.ring, self.run_dir / STEM, meta=meta)
        self.written = 0
        self.start()

    def run(self) -> None:
        self.writer.start()
        pending = list(self.events)
        with open(self.run_dir / "events.jsonl", "a") as events:
            t0 = time.monotonic()
            while self.written < len(self.rows):
                due = min(len(self.rows), int((time.monotonic() - t0) * self.rate))
                for i in range(self.written, due):
                    self.ring.row()[:] = self.rows[i]
                    self.ring.commit()
                    while pending and (pending[0]["cycle"] or 0) <= self.rows[i, 0]:
                        events.write(json.dumps(pending.pop(0)) + "\n")
                        events.flush()
                self.written = due
                time.sleep(0.005)
            for event in pending:
                events.write(json.dumps(event) + "\n")
        self.writer.stop({"fault": self.fault})
        (self.run_dir / "summary.json").write_text("{}")


READOUT = """JSON.stringify({
  state: document.getElementById("status").dataset.state,
  status: document.getElementById("status-text").textContent,
  cycle: document.getElementById("readout").dataset.cycle,
  shown_cycle: document.getElementById("readout-cycle").dataset.value,
  actuated: document.getElementById("readout-actuated").dataset.value,
  actuated_name: document.getElementById("readout-actuated").dataset.name,
  unactuated: document.getElementById("readout-unactuated").dataset.value,
  force: document.getElementById("readout-force").dataset.value,
  mode: document.getElementById("readout-mode").dataset.value,
  mode_name: document.getElementById("readout-mode").textContent,
  plant: document.getElementById("run-plant").textContent,
  controller: document.getElementById("run-controller").textContent,
  rate: document.getElementById("run-rate").textContent,
  faults: [...document.querySelectorAll("#events li.fault")].map((li) => li.textContent),
})"""


def _check_readout(shown: dict[str, Any], log: dict[str, np.ndarray]) -> int:
    """The readout's values are the telemetry of the cycle it shows; that cycle."""
    cycle = int(shown["cycle"])
    assert shown["shown_cycle"] == shown["cycle"]
    row = int(np.flatnonzero(log["cycle"] == cycle)[0])
    assert shown["actuated_name"] == "x"
    for key, column in (("actuated", "est_x"), ("unactuated", "est_theta"), ("force", "force_cmd")):
        written = log[column][row]
        if np.isnan(written):  # no estimate (a trip's cycle): shown as none
            assert shown[key] == "", (key, shown[key])
        else:
            assert float(shown[key]) == written, (key, shown[key], written)
    assert int(shown["mode"]) == int(log["mode"][row])
    return cycle


@pytest.mark.heavy
@pytest.mark.skipif(not Path(CHROMIUM).exists(), reason=f"no chromium at {CHROMIUM} (apt-get install chromium)")
def test_the_page_in_a_browser_shows_the_run_being_written(tmp_path):
    from tests.test_scope_live import ScopeProcess

    recorded, log = _record_run(tmp_path / "recorded")
    root = tmp_path / "replay-runs"
    scope = ScopeProcess(root / "latest")
    browser = None
    try:
        replay = Replay(recorded, log, root)
        browser = Browser(tmp_path)
        browser.call("Page.navigate", url=scope.url)
        # mid-run: live, the readout that of a cycle written
        deadline = time.monotonic() + 60
        while True:
            try:
                shown = json.loads(browser.evaluate(READOUT))
            except RuntimeError:  # the page still loading
                shown = {"state": "loading"}
            if shown["state"] == "live" and shown["cycle"] and int(shown["cycle"]) > 2000:
                break
            assert time.monotonic() < deadline, shown
            time.sleep(0.1)
        live_cycle = _check_readout(shown, log)
        assert live_cycle < len(log["cycle"]) - 500  # while the run was being written
        assert shown["plant"] == "cartpole" and shown["controller"] == "backstepping"
        assert shown["rate"].startswith("1000 Hz")
        browser.screenshot(tmp_path / "scope-live.png")
        replay.join(60)
        deadline = time.monotonic() + 30
        while shown["state"] != "ended":
            assert time.monotonic() < deadline, shown
            time.sleep(0.2)
            shown = json.loads(browser.evaluate(READOUT))
        time.sleep(0.3)  # a readout refresh and a frame after the last samples
        shown = json.loads(browser.evaluate(READOUT))
        assert _check_readout(shown, log) == int(log["cycle"][-1])  # the run's last cycle: the trip
        assert shown["mode_name"] == "FAULT" and "FAULT" in shown["status"]
        reason = replay.fault["reason"]
        assert any(reason in text for text in shown["faults"]), (reason, shown["faults"])
        shot = browser.screenshot(tmp_path / "scope-ended.png")
        shutil.copyfile(shot, SCREENSHOT_COPY)
        shutil.copyfile(tmp_path / "scope-live.png", SCREENSHOT_COPY.with_name("rtctl-scope-screenshot-live.png"))
    finally:
        if browser is not None:
            browser.close()
        rc, stderr = scope.stop()
    assert rc == 0, stderr
