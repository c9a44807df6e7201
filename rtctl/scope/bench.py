"""``python -m rtctl.scope.bench`` (``rtctl bench live``): what watching costs the loop.

On the wall-clock HIL (the rig and the daemon as processes, placed and real-time as
``rtctl demo`` runs them), one balanced run with the scope following it; windows of
``--window`` seconds alternate between no client and two (a page's SSE reader and a
Foxglove client subscribed to every channel, both in this process, on no pinned CPU,
as a browser would be). From the run's own telemetry, per condition: the loop's wake-up
lateness p50 / p99 / max, SYNC -> COMMAND p99, overruns, cycles without a SENSOR; and
the ratio of the two conditions. The edges of each window (``--margin``) are left out:
the window's boundary is known to the telemetry writer's 50 ms.
"""

from __future__ import annotations

import argparse
import http.client
import json
import math
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any
from urllib.parse import urlparse

import numpy as np

from ..harness import DaemonProcess, HarnessError, RigProcess, daemon_config
from ..jsonout import strict_dumps
from ..placement import machine_plan


def _say(text: str) -> None:
    print(f"bench live: {text}", file=sys.stderr, flush=True)


class PageReader(threading.Thread):
    """Reads the scope page's stream as a browser would, counting samples."""

    def __init__(self, url: str) -> None:
        super().__init__(daemon=True, name="bench-sse")
        self.url = urlparse(url)
        self.samples = 0
        self.stop_event = threading.Event()
        self.error: str | None = None
        self.start()

    def run(self) -> None:
        try:
            conn = http.client.HTTPConnection(self.url.hostname, self.url.port, timeout=10)
            conn.request("GET", "/stream")
            reply = conn.getresponse()
            if reply.status != 200:
                raise RuntimeError(f"stream answered {reply.status}")
            event = ""
            while not self.stop_event.is_set():
                line = reply.readline()
                if not line:
                    break
                if line.startswith(b"event: "):
                    event = line[7:].strip().decode()
                elif line.startswith(b"data: ") and event == "samples":
                    self.samples += len(json.loads(line[6:]))
            conn.close()
        except Exception as exc:  # noqa: BLE001 (reported with the figures)
            self.error = f"{type(exc).__name__}: {exc}"


class FoxgloveReader(threading.Thread):
    """A Foxglove WebSocket client subscribed to every channel, counting messages."""

    def __init__(self, url: str) -> None:
        super().__init__(daemon=True, name="bench-foxglove")
        self.url = url
        self.messages = 0
        self.stop_event = threading.Event()
        self.error: str | None = None
        self.start()

    def run(self) -> None:
        try:
            from websockets.sync.client import connect
        except ImportError:
            self.error = "the websockets package is not installed (pip install 'rtctl[test]')"
            return
        try:
            with connect(self.url, subprotocols=["foxglove.websocket.v1"], compression=None, max_size=None,
                         open_timeout=10) as ws:
                subscribed = 0
                while not self.stop_event.is_set():
                    try:
                        message = ws.recv(timeout=0.2)
                    except TimeoutError:
                        continue
                    if isinstance(message, str):
                        control = json.loads(message)
                        if control.get("op") == "advertise":
                            subs = []
                            for channel in control["channels"]:
                                subscribed += 1
                                subs.append({"id": subscribed, "channelId": channel["id"]})
                            ws.send(strict_dumps({"op": "subscribe", "subscriptions": subs}))
                    elif message[:1] == b"\x01":
                        self.messages += 1
        except Exception as exc:  # noqa: BLE001
            self.error = f"{type(exc).__name__}: {exc}"


def _newest_cycle(run: Path) -> int | None:
    from ..runtime.telemetry_files import load

    try:
        cycles = load(run, last_rows=1, columns=["cycle"])["cycle"]
    except (FileNotFoundError, KeyError, ValueError, OSError):
        return None
    return int(cycles[-1]) if len(cycles) else None


def _figures(log: dict[str, np.ndarray], rows: np.ndarray) -> dict[str, Any]:
    late = log["lateness_us"][rows]
    late = late[np.isfinite(late)]
    s2c = log["sync_to_command_us"][rows]
    s2c = s2c[np.isfinite(s2c)]

    def pct(a: np.ndarray, q: float) -> float:
        return float(np.percentile(a, q)) if len(a) else math.nan

    return {"cycles": int(len(rows)), "lateness_p50_us": pct(late, 50), "lateness_p99_us": pct(late, 99),
            "lateness_max_us": float(late.max()) if len(late) else math.nan,
            "sync_to_command_p99_us": pct(s2c, 99), "overruns": int(np.nansum(log["overrun"][rows])),
            "missed_sensors": int(np.sum(log["sensor_ok"][rows] == 0))}


def measure(duration_s: float, window_s: float, margin_s: float, rate: float, workdir: Path) -> dict[str, Any]:
    """The run and its figures (see the module's docstring)."""
    plan = machine_plan()
    if plan.refused:
        raise HarnessError(plan.refused)
    workdir.mkdir(parents=True, exist_ok=True)
    doc = {"rig": {"plant": "cartpole", "initial": {"theta": 0.05}, "hold": "until_driven"},
           "transport": {"kind": "serial"}}
    rig = RigProcess(workdir, doc, duration_s=duration_s + 180, args=plan.rig_args())
    scope = daemon = None
    windows: list[tuple[str, int, int]] = []   # (condition, first cycle, last cycle)
    clients: dict[str, int] = {"page_samples": 0, "foxglove_messages": 0}
    errors: list[str] = []
    try:
        info = rig.wait_ready()
        sections = plan.loop_sections()
        sections["loop"]["rate_hz"] = 1000.0
        sections.update(rig={"plant": "cartpole"}, controller={"gains": "tuned", "force_limit_n": 6.0},
                        daemon={"driver_watchdog_ms": 60.0})
        config = daemon_config(workdir, info, sections)
        runs = workdir / "rig-runs"
        scope = subprocess.Popen([sys.executable, "-m", "rtctl.scope", str(runs / "latest"), "--config", str(config),
                                  "--port", "0", "--foxglove-port", "0", "--rate", str(rate)],
                                 stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        words = scope.stdout.readline().split()
        if len(words) < 4:
            raise HarnessError(f"the scope did not start: {scope.stderr.read()[-800:]}")
        page_url, foxglove_url = words[1], words[3]
        daemon = DaemonProcess(workdir, config, "--autostart", "--duration", str(duration_s), "--no-socket", "--json")
        daemon.wait_ready()
        run = (runs / "latest").resolve()
        _say(f"{plan.describe()}; the scope at {page_url} and {foxglove_url}; {duration_s:g} s run, "
             f"windows of {window_s:g} s")
        start = time.monotonic()
        n_windows = int(duration_s // window_s)
        for i in range(n_windows):
            condition = "clients" if i % 2 else "none"
            readers: list[Any] = []
            if condition == "clients":
                readers = [PageReader(page_url), FoxgloveReader(foxglove_url)]
            first = _newest_cycle(run) or 0  # no row yet: the run starts in this window
            end = start + (i + 1) * window_s
            while time.monotonic() < end and daemon.proc.poll() is None:
                time.sleep(0.05)
            last = _newest_cycle(run)
            for reader in readers:
                reader.stop_event.set()
            for reader in readers:
                reader.join(5)
                if reader.error:
                    errors.append(reader.error)
            if readers:
                clients["page_samples"] += readers[0].samples
                clients["foxglove_messages"] += readers[1].messages
            if last is not None:
                windows.append((condition, first, last))
            _say(f"window {i + 1}/{n_windows}: {condition}, cycles {first}..{last}")
            if daemon.proc.poll() is not None:
                break
        rc, stdout, stderr = daemon.wait(timeout_s=duration_s + 60)
        daemon = None
        if rc not in (0, 1) or not stdout.strip().startswith("{"):
            raise HarnessError(f"the daemon exited {rc}: {stderr[-800:]}")
        summary = json.loads(stdout)
    finally:
        if daemon is not None:
            daemon.signal()
            daemon.wait()
        if scope is not None:
            scope.terminate()
            try:
                scope.wait(timeout=10)
            except subprocess.TimeoutExpired:
                scope.kill()
        rig.stop()
    from ..runtime.telemetry_files import load

    log = load(run, columns=["cycle", "lateness_us", "sync_to_command_us", "overrun", "sensor_ok", "mode"])
    margin = int(margin_s * 1000)
    chosen: dict[str, list[np.ndarray]] = {"none": [], "clients": []}
    for n, (condition, first, last) in enumerate(windows):
        lo = first + margin + (int(2000) if n == 0 else 0)  # the first window: past the catch
        hi = last - margin
        rows = np.flatnonzero((log["cycle"] >= lo) & (log["cycle"] < hi) & (log["mode"] == 3))
        chosen[condition].append(rows)
    figures = {c: _figures(log, np.concatenate(r) if r else np.empty(0, dtype=int)) for c, r in chosen.items()}
    ratio = {k: (figures["clients"][k] / figures["none"][k] if figures["none"][k] else math.nan)
             for k in ("lateness_p50_us", "lateness_p99_us", "lateness_max_us", "sync_to_command_p99_us")}
    return {"duration_s": duration_s, "window_s": window_s, "margin_s": margin_s, "rate": rate, "run": str(run),
            "placement": plan.describe(), "fault": summary.get("fault"), "conditions": figures, "ratio": ratio,
            "clients_received": clients, "client_errors": errors, "windows": windows}


def format_report(report: dict[str, Any]) -> str:
    head = (f"live view's cost to the loop: {report['duration_s']:g} s balanced at 1000 Hz, windows of "
            f"{report['window_s']:g} s alternating; two clients = a page's SSE stream + a Foxglove client, "
            f"{report['rate']:g} samples/s each")
    rows = [f"{'condition':<24}{'cycles':>8}{'late p50':>10}{'p99':>9}{'max':>9}{'S->C p99':>10}"
            f"{'overruns':>10}{'no SENSOR':>11}   (us)"]
    for name, label in (("none", "no client"), ("clients", "two clients")):
        f = report["conditions"][name]
        rows.append(f"{label:<24}{f['cycles']:>8}{f['lateness_p50_us']:>10.1f}{f['lateness_p99_us']:>9.1f}"
                    f"{f['lateness_max_us']:>9.1f}{f['sync_to_command_p99_us']:>10.1f}{f['overruns']:>10}"
                    f"{f['missed_sensors']:>11}")
    r = report["ratio"]
    rows.append(f"{'ratio clients / none':<24}{'':>8}{r['lateness_p50_us']:>10.2f}{r['lateness_p99_us']:>9.2f}"
                f"{r['lateness_max_us']:>9.2f}{r['sync_to_command_p99_us']:>10.2f}")
    c = report["clients_received"]
    tail = [f"the clients received {c['page_samples']} samples (page) and {c['foxglove_messages']} messages "
            f"(Foxglove); run {report['run']}; {report['placement']}"]
    if report["fault"]:
        tail.append(f"the run FAULTED: {report['fault']}")
    tail += [f"client error: {e}" for e in report["client_errors"]]
    return "\n".join([head, *rows, *tail])


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="rtctl bench live", description=__doc__.split("\n\n")[1])
    parser.add_argument("--duration", type=float, default=80.0, help="seconds of the balanced run (default 80)")
    parser.add_argument("--window", type=float, default=10.0, help="seconds of each condition's window (default 10)")
    parser.add_argument("--margin", type=float, default=0.25, help="seconds left out at each window's edges")
    parser.add_argument("--rate", type=float, default=100.0, help="the scope's samples per second (default 100)")
    parser.add_argument("--out", help="working directory (default: a temporary one, kept)")
    parser.add_argument("--json", action="store_true", help="print the report as JSON")
    args = parser.parse_args(argv)
    if not (args.duration >= 2 * args.window > 0 and args.margin >= 0 and args.window > 2 * args.margin):
        parser.error("need --duration >= 2 x --window > 0 and --window > 2 x --margin >= 0")
    workdir = Path(args.out) if args.out else Path(tempfile.mkdtemp(prefix="rtctl-bench-live-"))
    try:
        report = measure(args.duration, args.window, args.margin, args.rate, workdir)
    except HarnessError as exc:
        print(f"rtctl bench live: {exc}", file=sys.stderr)
        return 1
    print(strict_dumps(report, indent=1) if args.json else format_report(report))
    return 0


if __name__ == "__main__":
    sys.exit(main())
