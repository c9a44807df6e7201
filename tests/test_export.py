"""``rtctl export RUN --mcap|--csv|--mat`` on a real run of the lockstep HIL bench.

One run is shared by the module: the daemon with its control socket, the operator's
commands by ``rtctl ctl`` (arm, start, a set point), a driver reboot that trips it, reset
and a second arming, then the safe stop; segments of 1 MB, so the run rotates. Lockstep:
rig time is the cycle count, nothing asserted depends on the machine's load.
"""

from __future__ import annotations

import csv
import json
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from rtctl.export import ExportError, export_run
from rtctl.harness import DaemonProcess, daemon_config
from rtctl.runtime.ctl import send_command
from rtctl.runtime.telemetry_files import load, load_meta, segment_stems
from tests.rig_runs import daemon_sections, rig_doc, start_rig

REPO = Path(__file__).resolve().parent.parent
FOXGLOVE_TYPES = {"number", "integer", "string", "boolean", "object"}  # one type a field (parseJsonSchema)


def _wait(sock: str, predicate, what: str, timeout_s: float = 120.0) -> dict:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        state = send_command(sock, "status")
        if predicate(state):
            return state
        time.sleep(0.05)
    raise AssertionError(f"{what} not within {timeout_s:g} s: {state}")


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory) -> Path:
    work = tmp_path_factory.mktemp("export-run")
    rig = start_rig(work, rig_doc(lockstep=True, initial={"theta": 0.1}, faults={"driver_reboot_at_s": [6.0]}), 300)
    commands = []  # what this test did, for a daemon that does not write events.jsonl itself
    try:
        info = rig.wait_ready()
        config = daemon_config(work, info, daemon_sections(lockstep=True, telemetry={"rotate_mb": 1}))
        sock = str(work / "rig.sock")
        daemon = DaemonProcess(work, config)
        daemon.wait_ready()

        def ctl(*args: str) -> None:
            done = subprocess.run([sys.executable, "-m", "rtctl.cli", "ctl", "--config", str(config), *args],
                                  capture_output=True, text=True, timeout=60)
            assert done.returncode == 0, done.stderr
            commands.append({"t_unix": time.time(), "cycle": send_command(sock, "status")["cycle"],
                             "kind": "command", "text": f"operator {' '.join(args)}", "cmd": args[0],
                             "arg": args[1] if len(args) > 1 else None, "peer": None, "ok": True,
                             "reply": done.stdout.strip()})

        ctl("arm")
        ctl("start")
        _wait(sock, lambda s: s["mode"] == "RUNNING", "the catch")
        ctl("setpoint", "x=0.05")
        _wait(sock, lambda s: s["mode"] == "FAULT", "the driver reboot's trip")
        ctl("reset")
        ctl("arm")
        armed = _wait(sock, lambda s: s["mode"] == "ARMED", "the second arming")
        _wait(sock, lambda s: s["cycle"] > armed["cycle"] + 1500, "cycles of the second arming")
        ctl("stop")
        daemon.signal()
        rc, _, stderr = daemon.wait()
        assert rc == 0, stderr[-2000:]
    finally:
        rig.stop()
    run = (work / "rig-runs" / "latest").resolve()
    if not (run / "events.jsonl").is_file():  # a daemon from before events.jsonl: the test writes one
        sidecar = [{"t_unix": None, "cycle": e["cycle"], "kind": "note", "text": e["text"]}
                   for e in load_meta(run).get("events", [])]
        lines = [json.dumps({k: v for k, v in e.items() if v is not None}) for e in sidecar + commands]
        (run / "events.jsonl").write_text("\n".join(lines) + "\n")
    return run


def _events(run: Path) -> list[dict]:
    return [json.loads(line) for line in (run / "events.jsonl").read_text().splitlines() if line.strip()]


def _read_mcap(path: Path):
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        messages: dict[str, list] = {}
        for schema, channel, message in reader.iter_messages(log_time_order=False):
            messages.setdefault(channel.topic, []).append((schema, message))
        metadata = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
        attachments = {a.name: a.data for a in reader.iter_attachments()}
    return summary, messages, metadata, attachments


def _parts(log: dict) -> list[int]:
    """The first row of each arming (the deadline clock restarts)."""
    d = log["deadline_ns"]
    return [0, *(np.flatnonzero(d[1:] <= d[:-1]) + 1).tolist()]


@pytest.mark.heavy
def test_the_run_has_what_the_exports_are_judged_on(run_dir):
    log = load(run_dir)
    assert len(segment_stems(run_dir)) >= 3  # rotated
    assert (log["mode"] == 5).any() and (log["mode"] == 3).any()  # a FAULT, after balancing
    assert len(_parts(log)) == 2  # two armings
    kinds = {e["kind"] for e in _events(run_dir)}
    assert {"command", "fault" if "fault" in kinds else "note"} <= kinds
    assert np.isnan(log["lateness_us"]).all()  # lockstep: a column of NaN for the exports to carry


def test_mcap_every_row_every_column_every_event_valid_schemas(run_dir, tmp_path):
    (out,) = export_run(run_dir, "mcap", tmp_path / "run.mcap")
    assert out == tmp_path / "run.mcap" and not list(tmp_path.glob(".*part"))
    summary, messages, metadata, attachments = _read_mcap(out)
    log = load(run_dir)
    columns = list(json.loads(metadata["rtctl.run"]["columns"]))
    assert columns == list(load_meta(run_dir)["columns"])
    rows = messages["/rtctl/telemetry"]
    assert len(rows) == len(log["cycle"])
    for i, (_, message) in enumerate(rows):
        values = json.loads(message.data)
        for c in columns:
            if np.isfinite(log[c][i]):
                assert values[c] == log[c][i] and np.signbit(values[c]) == np.signbit(log[c][i]), (i, c)
            else:  # JSON has no NaN: left out of the row
                assert c not in values, (i, c)
        assert message.log_time == message.publish_time
    times = np.array([m.log_time for _, m in rows], dtype=np.int64)
    assert (np.diff(times) > 0).all()
    starts = {e["cycle"]: e["start_unix_ns"] for e in _events(run_dir) if e.get("kind") == "clock"}
    starts.update({e["cycle"]: e["start_unix_ns"] for e in load_meta(run_dir).get("clock_starts", [])})
    parts = _parts(log)
    if starts:  # the daemon dates each arming: its rows are its start + deadline_ns ...
        previous = None
        for lo, hi in zip(parts, parts[1:] + [len(times)]):
            base = starts[int(log["cycle"][lo])]
            if previous is not None:  # ... unless that is before the last row of the one before (lockstep:
                base = max(base, previous + 1_000_000)  # rig time outruns the wall clock): then a period after it
            expected = base + log["deadline_ns"][lo:hi].astype(np.int64)
            assert np.array_equal(times[lo:hi], expected)
            previous = int(expected[-1])
    else:  # dated by the events: within the run's wall-clock span
        t_events = [e["t_unix"] for e in _events(run_dir) if e.get("t_unix") is not None]
        assert min(t_events) - 1 <= times[0] / 1e9 and times[-1] / 1e9 <= max(t_events) + 1
    # every event, in order, with its fields (nulls left out, a non-text arg as its JSON text)
    events = [json.loads(m.data) for _, m in messages["/rtctl/events"]]
    expected_events = _events(run_dir)
    assert len(events) == len(expected_events)
    for got, want in zip(events, expected_events):
        want = {k: (v if k != "arg" or isinstance(v, str) else json.dumps(v)) for k, v in want.items()
                if v is not None and k != "time"}
        assert {k: got[k] for k in want} == want
    assert any(e["kind"] == "command" and e["cmd"] == "setpoint" for e in events)
    assert any("FAULT at cycle" in e["text"] for e in events)
    # schemas: JSON Schema, of the types Foxglove's parser takes, and the messages valid against them
    schemas = {}
    for topic, entries in messages.items():
        schema = entries[0][0]
        assert schema.encoding == "jsonschema"
        schemas[topic] = json.loads(schema.data)
        assert schemas[topic]["type"] == "object"
        for name, prop in schemas[topic]["properties"].items():
            assert prop["type"] in FOXGLOVE_TYPES, (topic, name)
    assert set(schemas["/rtctl/telemetry"]["properties"]) == set(columns)
    assert schemas["/rtctl/telemetry"]["properties"]["est_x"]["description"] == "m"
    jsonschema = _jsonschema()
    if jsonschema is not None:
        for topic, entries in messages.items():
            jsonschema.Draft202012Validator.check_schema(schemas[topic])
            validator = jsonschema.Draft202012Validator(schemas[topic])
            for _, message in entries[:: max(1, len(entries) // 500)]:
                validator.validate(json.loads(message.data))
    # metadata: the run, the units, the provenance; the files it used attached
    sidecar = load_meta(run_dir)
    assert metadata["rtctl.run"]["plant"] == "cartpole"
    assert float(metadata["rtctl.run"]["input_limit"]) == sidecar["input_limit"]
    assert json.loads(metadata["rtctl.run"]["faults"]) == sidecar["faults"]
    assert metadata["rtctl.units"] == sidecar["units"]
    assert summary.statistics.channel_message_counts
    if (run_dir / "provenance.json").is_file():
        provenance = json.loads((run_dir / "provenance.json").read_text())
        assert {k: json.loads(v) if not isinstance(provenance[k], str) else v
                for k, v in metadata["rtctl.provenance"].items()} == provenance
        copies = [f["copy"] for f in provenance["files"]]
        assert set(copies) <= set(attachments)
        assert all(attachments[c] == (run_dir / c).read_bytes() for c in copies)


def _jsonschema():
    try:
        import jsonschema
    except ImportError:  # not a dependency of rtctl; the structural checks above still ran
        return None
    return jsonschema


def test_csv_round_trips_exactly_with_names_and_units(run_dir, tmp_path):
    telemetry, events = export_run(run_dir, "csv", tmp_path / "lab")
    assert (telemetry.name, events.name) == ("lab-telemetry.csv", "lab-events.csv")
    log = load(run_dir)
    units = load_meta(run_dir)["units"]
    with open(telemetry, newline="") as f:
        reader = csv.reader(f)
        head = next(reader)
        cells = list(reader)
    assert head[0] == "t_unix [s since the epoch]"
    names = [h.split(" [")[0] for h in head[1:]]
    assert names == list(load_meta(run_dir)["columns"])
    for h, name in zip(head[1:], names):
        assert h == (f"{name} [{units[name]}]" if units[name] else name)
    assert len(cells) == len(log["cycle"])
    table = np.array(cells, dtype=object)
    for j, name in enumerate(names, 1):
        back = np.array([float(v) for v in table[:, j]])
        assert np.array_equal(back, log[name], equal_nan=True), name
        assert np.array_equal(np.signbit(back), np.signbit(log[name])), name
    t = np.array([float(v) for v in table[:, 0]])
    assert (np.diff(t) >= 0).all()
    with open(events, newline="") as f:
        rows = list(csv.DictReader(f))
    want = _events(run_dir)
    assert len(rows) == len(want)
    assert [r["text"] for r in rows] == [e["text"] for e in want]
    assert [int(r["cycle"]) for r in rows] == [e["cycle"] for e in want]
    for r, e in zip(rows, want):
        assert r["kind"] == e["kind"]
        if e.get("t_unix") is not None:
            assert float(r["t_unix"]) == e["t_unix"]
        if e.get("kind") == "fault":
            assert r["reason"] == e["reason"]
        if e.get("kind") == "command":
            assert r["cmd"] == e["cmd"] and r["ok"] == ("true" if e["ok"] else "false")
            if e.get("peer"):
                assert int(r["peer_pid"]) == e["peer"]["pid"]


def test_a_rotated_run_exports_every_segment_in_order_and_one_segment_alone(run_dir, tmp_path):
    stems = segment_stems(run_dir)
    pieces = [load(stem, columns=["cycle"])["cycle"] for stem in stems]
    (whole,) = export_run(run_dir, "mcap", tmp_path / "whole.mcap")
    _, messages, _, _ = _read_mcap(whole)
    cycles = [json.loads(m.data)["cycle"] for _, m in messages["/rtctl/telemetry"]]
    assert np.array_equal(cycles, np.concatenate(pieces))
    (one,) = export_run(stems[1], "mcap", tmp_path / "one.mcap")
    _, messages, _, _ = _read_mcap(one)
    assert [json.loads(m.data)["cycle"] for _, m in messages["/rtctl/telemetry"]] == pieces[1].tolist()
    first, after = pieces[1][0], pieces[2][0]
    assert all(first <= json.loads(m.data)["cycle"] < after for _, m in messages.get("/rtctl/events", []))


def test_mat_writes_each_segment_as_the_daemon_would(run_dir, tmp_path):
    from scipy.io import loadmat

    stems = segment_stems(run_dir)
    written = export_run(run_dir, "mat", tmp_path)
    assert [p.name for p in written] == [f"{s.name}.mat" for s in stems]
    for stem, path in zip(stems, written):
        mat, log = loadmat(path), load(stem)
        for name, values in log.items():
            assert mat[name].shape == (1, len(values))
            assert np.array_equal(mat[name][0], values, equal_nan=True), name


def test_an_older_run_sidecar_events_no_wall_clock(run_dir, tmp_path):
    """A run from before events.jsonl and start_unix_ns: the sidecar's events, each at its cycle's row."""
    old = tmp_path / "20261224-081500-3"
    shutil.copytree(run_dir, old)
    for name in ("events.jsonl", "provenance.json"):
        (old / name).unlink(missing_ok=True)
    for stem in segment_stems(old):
        sidecar = stem.with_name(stem.name + ".json")
        meta = json.loads(sidecar.read_text())
        for key in ("start_unix_ns", "clock_starts", "provenance"):
            meta.pop(key, None)
        if meta.get("events"):
            meta["events"] = [{"cycle": e["cycle"], "time": "08:15:01", "text": e["text"]} for e in meta["events"]]
        sidecar.write_text(json.dumps(meta))
    sidecar_events = load_meta(old)["events"]
    (out,) = export_run(old, "mcap", None)
    assert out == tmp_path / "20261224-081500-3.mcap"
    _, messages, metadata, _ = _read_mcap(out)
    assert "rtctl.provenance" not in metadata and metadata["rtctl.run"]["events_source"] == "sidecar"
    rows = {json.loads(m.data)["cycle"]: m.log_time for _, m in messages["/rtctl/telemetry"]}
    times = list(rows.values())
    assert times[0] == int(time.mktime(time.strptime("20261224-081500", "%Y%m%d-%H%M%S")) * 1e9)
    assert all(b > a for a, b in zip(times, times[1:]))
    events = [(json.loads(m.data), m.log_time) for _, m in messages["/rtctl/events"]]
    assert [e["text"] for e, _ in events] == [e["text"] for e in sidecar_events]
    for event, t in events:
        if event["cycle"] in rows:
            assert t == rows[event["cycle"]]


def test_bad_inputs_are_export_errors_naming_the_path(run_dir, tmp_path):
    with pytest.raises(ExportError, match="no such run") as missing:
        export_run(tmp_path / "nope", "mcap", None)
    assert str(tmp_path / "nope") in str(missing.value)
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(ExportError, match="no telemetry") as none:
        export_run(empty, "csv", None)
    assert str(empty) in str(none.value)
    broken = tmp_path / "broken"
    shutil.copytree(run_dir, broken)
    sidecar = segment_stems(broken)[1].with_name(segment_stems(broken)[1].name + ".json")
    (broken / f"{sidecar.stem}.npz").unlink()
    sidecar.write_text("{not json")
    with pytest.raises(ExportError, match="unreadable") as unreadable:
        export_run(broken, "mcap", tmp_path / "x.mcap")
    assert sidecar.stem in str(unreadable.value) and not (tmp_path / "x.mcap").exists()
    with pytest.raises(ExportError, match="does not exist") as nowhere:
        export_run(run_dir, "mcap", tmp_path / "no" / "where.mcap")
    assert str(tmp_path / "no" / "where.mcap") in str(nowhere.value)
    with pytest.raises(ExportError, match="is a directory"):
        export_run(run_dir, "mcap", tmp_path)
    bad_events = tmp_path / "bad-events"
    shutil.copytree(run_dir, bad_events)
    (bad_events / "events.jsonl").write_text('{"cycle": 1, "text": "ok"}\nnot json\n{"cycle": 2, "text": "x"}\n')
    with pytest.raises(ExportError, match="line 2 is not JSON") as bad_line:
        export_run(bad_events, "csv", tmp_path / "b")
    assert str(bad_events / "events.jsonl") in str(bad_line.value)
    with pytest.raises(ExportError, match="unknown export format"):
        export_run(run_dir, "parquet", None)


def test_a_failed_export_leaves_no_file_under_its_name(run_dir, tmp_path, monkeypatch):
    import rtctl.export_mcap as export_mcap

    def fail(self, block):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(export_mcap.RowJson, "__call__", fail)
    with pytest.raises(ExportError, match="No space left") as full:
        export_run(run_dir, "mcap", tmp_path / "full.mcap")
    assert str(tmp_path / "full.mcap") in str(full.value)
    assert list(tmp_path.iterdir()) == []


def test_a_half_written_last_event_line_is_left_out(run_dir, tmp_path):
    copy = tmp_path / "run"
    shutil.copytree(run_dir, copy)
    with open(copy / "events.jsonl", "a") as f:
        f.write('{"t_unix": 1.0, "cycle": 9')  # the daemon mid-line
    _, events = export_run(copy, "csv", tmp_path / "c")
    assert len(list(csv.DictReader(open(events, newline="")))) == len(_events(run_dir))


def test_the_cli_prints_the_paths_and_exits_0(run_dir, tmp_path):
    out = tmp_path / "cli.mcap"
    done = subprocess.run([sys.executable, "-m", "rtctl.cli", "export", str(run_dir), "--mcap",
                           "--out", str(out)], capture_output=True, text=True, timeout=300, cwd=REPO)
    assert done.returncode == 0, done.stderr
    assert done.stdout.split() == [str(out)] and out.stat().st_size > 0
    done = subprocess.run([sys.executable, "-m", "rtctl.cli", "export", str(tmp_path / "nope"),
                           "--csv"], capture_output=True, text=True, timeout=300, cwd=REPO)
    assert done.returncode == 2 and "no such run" in done.stderr and str(tmp_path / "nope") in done.stderr
