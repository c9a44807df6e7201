"""Every JSON the project writes is strict: no NaN or Infinity (which JavaScript, Go and
Rust parsers reject); a figure that does not exist is null (issue 31, item 4).

The outputs cheap enough run as the user runs them (subprocesses); the expensive ones are
checked in-process through the function that writes them; and every writer in the source
is held to the one helper."""

from __future__ import annotations

import math
import re
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

import hil.strict_json
import rtctl.jsonout
from rtctl.jsonout import strict_dumps, strict_loads

ROOT = Path(__file__).resolve().parent.parent

AWKWARD = {
    "nan": math.nan, "inf": math.inf, "-inf": -math.inf, "finite": 1.5, "int": 3, "flag": True, "none": None,
    "np_nan32": np.float32("nan"), "np_inf64": np.float64("inf"), "np_int": np.int64(7), "np_bool": np.bool_(False),
    "array": np.array([[1.0, np.nan], [np.inf, 2.0]]), "tuple": (1, math.nan, ("x", -math.inf)),
    "nested": [{"deep": [math.nan, {"deeper": np.float32(0.5)}]}],
    np.int64(4): "numpy key",
}


def rtctl_cli(*argv: str, timeout: float = 300) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "rtctl.cli", *argv], capture_output=True, text=True, timeout=timeout)


def assert_strict(text: str) -> object:
    """Parsed as a strict parser parses it (NaN, Infinity, -Infinity refused)."""
    assert not re.search(r"\b(NaN|-?Infinity)\b", text), text[:400]
    return strict_loads(text)


# -- the helper --------------------------------------------------------------------------------
def test_non_finite_figures_are_null_and_numpy_values_plain():
    data = strict_loads(strict_dumps(AWKWARD))
    assert data == {
        "nan": None, "inf": None, "-inf": None, "finite": 1.5, "int": 3, "flag": True, "none": None,
        "np_nan32": None, "np_inf64": None, "np_int": 7, "np_bool": False,
        "array": [[1.0, None], [None, 2.0]], "tuple": [1, None, ["x", None]],
        "nested": [{"deep": [None, {"deeper": 0.5}]}], "4": "numpy key",
    }


def test_default_is_made_strict_too_and_allow_nan_cannot_be_turned_on():
    class Odd:
        pass

    assert strict_loads(strict_dumps({"p": Path("/x"), "o": Odd()}, default=lambda o: str(o) if isinstance(o, Path)
                                     else math.nan)) == {"p": "/x", "o": None}
    with pytest.raises(TypeError):  # without a default an object is still an error, not a silent string
        strict_dumps({"o": Odd()})
    with pytest.raises(ValueError, match="allow_nan"):
        strict_dumps({}, allow_nan=True)


@pytest.mark.parametrize("text", ['{"a": NaN}', '[Infinity]', '{"b": -Infinity}'])
def test_the_strict_parser_refuses_what_others_refuse(text):
    with pytest.raises(ValueError, match="not strict JSON"):
        strict_loads(text)


def test_the_hil_copy_is_the_same_code():
    """hil may not import rtctl: it keeps a copy, identical after the module docstring."""
    def code(module) -> str:
        text = Path(module.__file__).read_text()
        return text[text.index('"""', 3) + 3:]

    assert code(hil.strict_json) == code(rtctl.jsonout)
    assert hil.strict_json.strict_dumps(AWKWARD, indent=1) == strict_dumps(AWKWARD, indent=1)


# -- every writer goes through it -------------------------------------------------------------
WRITER = re.compile(r"\bjson\.dumps?\(")


def test_no_writer_makes_json_but_through_the_helper():
    """A json.dump(s) call left in the source is a writer that can emit NaN. (Until the lead's
    one-line change, rtctl/runtime/daemon.py's summary.json is one: issue 31, item 4.)"""
    assert WRITER.search("x.write_text(json.dumps(d))") and WRITER.search("json.dump(d, fh)")  # the scan sees them
    helpers = {ROOT / "rtctl" / "jsonout.py", ROOT / "hil" / "strict_json.py"}
    found = [f"{p.relative_to(ROOT)}:{n}: {line.strip()}"
             for d in ("rtctl", "hil", "firmware_protocol") for p in sorted((ROOT / d).rglob("*.py")) if p not in helpers
             for n, line in enumerate(p.read_text().splitlines(), 1) if WRITER.search(line)]
    assert not found, "write through rtctl.jsonout.strict_dumps (hil: hil.strict_json): " + "; ".join(found)


# -- the outputs, as users get them -----------------------------------------------------------
def test_sim_json_has_null_for_an_infinite_figure():
    """The shipped cart-pole chain's last stage has an unbounded region: rho = inf -> null."""
    out = rtctl_cli("sim", "cartpole", "--duration", "2", "--json")
    assert out.returncode in (0, 1), out.stderr
    summary = assert_strict(out.stdout)
    text = strict_dumps(summary)
    assert '"rho": null' in text


def test_bench_protocol_json_is_strict():
    out = rtctl_cli("bench", "protocol", "--json", "--calls", "200")
    assert out.returncode == 0, out.stderr
    assert "paths" in assert_strict(out.stdout)


def test_bench_ctl_json_is_strict():
    out = rtctl_cli("bench", "ctl", "--json", "--calls", "2")
    assert out.returncode == 0, out.stderr
    result = assert_strict(out.stdout)
    assert result["calls"] == 2 and result["ctl"]["median_s"] > 0 and result["python"]["median_s"] > 0


def test_ctl_json_and_the_socket_reply_are_strict(tmp_path):
    """The daemon's handler may hold a NaN estimate: the socket sends null, ctl prints null."""
    import socket

    from rtctl.ctl_bench import status_reply, status_server

    reply = status_reply()
    reply["state"]["theta"]["value"] = math.nan
    reply["reference_m"] = np.float64(0.25)
    reply["driver"]["state_age_s"] = math.inf
    sock = tmp_path / "d.sock"
    with status_server(sock, lambda request: reply):
        with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:  # the raw bytes on the wire
            s.settimeout(10)
            s.connect(str(sock))
            s.sendall(b'{"cmd": "status"}\n')
            raw = b""
            while not raw.endswith(b"\n"):
                raw += s.recv(65536)
        wire = assert_strict(raw.decode())
        out = rtctl_cli("ctl", "--socket", str(sock), "--json", "status", timeout=60)
        shown = rtctl_cli("ctl", "--socket", str(sock), "status", timeout=60)
    assert wire["state"]["theta"]["value"] is None and wire["driver"]["state_age_s"] is None
    assert out.returncode == 0, out.stderr
    printed = assert_strict(out.stdout)
    assert printed["state"]["theta"]["value"] is None and printed["reference_m"] == 0.25
    assert shown.returncode == 0 and "theta = - rad" in shown.stdout, shown.stdout + shown.stderr


def test_telemetry_sidecar_is_strict(tmp_path):
    from rtctl.runtime.telemetry import TelemetryRing, TelemetryWriter
    from rtctl.runtime.telemetry_files import STEM

    ring = TelemetryRing(("cycle", "x"), 64)
    writer = TelemetryWriter(ring, tmp_path / STEM, meta={"rate_hz": 1000.0, "gain": math.nan, "limit": math.inf,
                                                          "arr": np.array([np.nan, 1.0])})
    writer.start()
    for k in range(10):
        row = ring.row()
        row[0], row[1] = k, math.nan
        ring.commit()
    writer.stop({"settling_s": math.nan})
    sidecars = sorted(tmp_path.rglob("*.json"))
    assert sidecars
    for path in sidecars:
        meta = assert_strict(path.read_text())
        assert meta["gain"] is None and meta["limit"] is None and meta["arr"] == [None, 1.0]


def test_hil_ground_truth_summary_is_strict(tmp_path):
    from hil.truth import read_truth, write_npz

    write_npz(tmp_path / "t.npz", {"t": np.zeros(3)}, {"run": {"real_time_factor": math.nan, "wall_s": math.inf}})
    with np.load(tmp_path / "t.npz") as data:
        text = str(data["summary_json"])
    assert assert_strict(text) == {"run": {"real_time_factor": None, "wall_s": None}}
    assert read_truth(tmp_path / "t.npz")[1]["run"]["wall_s"] is None


def test_demo_report_rows_are_strict():
    """A run that never balanced has every figure NaN: the report says null."""
    from rtctl.demo import RunResult

    row = RunResult("tuned", verdict="did not run").row()
    assert any(isinstance(v, float) and math.isnan(v) for v in row.values())
    report = assert_strict(strict_dumps({"runs": [row]}, indent=1, default=str))
    assert report["runs"][0]["rms_theta"] is None


def test_limit_cache_is_strict(tmp_path):
    from rtctl.design.limit import _store

    _store(tmp_path / "c.json", {"scale": math.inf, "values": np.array([1.0, np.nan])})
    assert assert_strict((tmp_path / "c.json").read_text()) == {"scale": None, "values": [1.0, None]}


@pytest.mark.realtime
def test_hil_summary_and_ready_file_are_strict(tmp_path):
    """The HIL rig on the wall clock for half a second (flock /tmp/rtctl-wallclock.lock)."""
    config = tmp_path / "hil.toml"
    config.write_text(f'[rig]\nplant = "cartpole"\n\n[transport]\nkind = "serial"\nserial_link = "{tmp_path}/tty"\n')
    ready, summary = tmp_path / "ready.json", tmp_path / "summary.json"
    proc = subprocess.Popen([sys.executable, "-m", "hil", "-c", str(config), "--duration", "1.0", "--quiet",
                             "--ready-file", str(ready), "--summary", str(summary)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    seen = None
    while proc.poll() is None and seen is None:
        if ready.exists():
            seen = ready.read_text()
        time.sleep(0.01)
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == 0, err
    assert seen is not None and assert_strict(seen)["plant"] == "cartpole"
    assert assert_strict(summary.read_text())["run"]["stop_reason"] == "duration"
