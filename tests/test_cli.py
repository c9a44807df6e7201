"""The command line as a user meets it."""

import json
import os
import subprocess
import sys

import pytest

import plants
from rtctl.cli import main


def test_list_names_every_plant_with_states(capsys):
    assert main(["sim", "--list"]) == 0
    out = capsys.readouterr().out
    for name in plants.NAMES:
        assert name in out
    assert "theta_dot" in out


def test_json_has_the_promised_fields(capsys):
    assert main(["sim", "cartpole", "--duration", "4", "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    for key in ("plant", "converged", "time_to_converge_s", "max_abs_u", "max_abs_input", "psi_singular_at_s", "final_state"):
        assert key in summary
    assert summary["plant"] == "cartpole"
    assert set(summary["final_state"]) == set(plants.get("cartpole").state_names)
    assert summary["max_abs_input"] <= 6.0 + 1e-12


def test_book_gains_report_what_happens(capsys):
    """From the project's 0.1 rad the book's cart-pole gains drive psi through zero (exit 1: not converged)."""
    assert main(["sim", "cartpole", "--gains", "book", "--json"]) == 1
    summary = json.loads(capsys.readouterr().out)
    assert summary["converged"] is False
    assert summary["psi_singular_at_s"] is not None and summary["psi_singular_at_s"] < 5.0


def test_small_angle_converges_with_book_gains(capsys):
    assert main(["sim", "cartpole", "--gains", "book", "--ic", "theta=0.02", "--duration", "10", "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["converged"] is True and summary["psi_singular_at_s"] is None


def test_plot_writes_a_png(tmp_path, capsys):
    target = tmp_path / "run.png"
    assert main(["sim", "crane", "--duration", "0.5", "--plot", str(target)]) == 1  # too short to converge
    assert target.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.parametrize("argv,needle", [
    (["sim", "nope"], "unknown plant 'nope'"),
    (["sim", "cartpole", "--ic", "theta"], "is not NAME=VALUE"),
    (["sim", "cartpole", "--ic", "theta=x"], "is not a number"),
    (["sim", "cartpole", "--ic", "phi=1"], "has no state 'phi'"),
    (["sim", "cartpole", "--gains", "/no/such.toml"], "not found"),
    (["sim"], "name a plant"),
])
def test_bad_input_is_one_line_and_exit_2(argv, needle, capsys):
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert needle in err and err.count("\n") == 1 and "Traceback" not in err


def test_bad_gains_file_names_the_key(tmp_path, capsys):
    path = tmp_path / "g.toml"
    path.write_text("[gains]\nK = [[1.0]]\nc1 = 1\nc2 = 2\n")
    assert main(["sim", "cartpole", "--gains", str(path)]) == 2
    assert "gains.lambda" in capsys.readouterr().err


def test_gains_file_is_used(tmp_path, capsys):
    path = tmp_path / "g.toml"
    path.write_text('[gains]\nplant = "cartpole"\nK1 = [[1.0]]\nK2 = [[1.0]]\nc1 = 10\nc2 = 10\nlambda = 0.001\n')
    assert main(["sim", "cartpole", "--gains", str(path), "--duration", "0.2", "--json"]) == 1  # too short
    assert json.loads(capsys.readouterr().out)["gains"]["source"] == str(path)


def test_console_script_runs():
    out = subprocess.run([sys.executable, "-m", "rtctl.cli", "sim", "--list"], capture_output=True, text=True)
    assert out.returncode == 0 and "cartpole" in out.stdout


def test_ctl_status_into_a_closed_pipe_prints_no_traceback(tmp_path):
    """`rtctl ctl status | head -3`: the reader closes the pipe early; no BrokenPipeError."""
    import socket as socketlib
    import subprocess
    import sys
    import threading

    path = tmp_path / "fake.sock"
    server = socketlib.socket(socketlib.AF_UNIX, socketlib.SOCK_STREAM)
    server.bind(str(path))
    server.listen(1)
    reply = json.dumps({"ok": True, "mode": "IDLE", "cycle": 0, "plant": "cartpole", "controller": "x",
                        "driver": {"state": "IDLE", "state_age_s": 0.1, "faults": []}, "fault": None,
                        "reference_m": 0.0, "counters": {k: 0 for k in (
                            "cycles", "sensors_missing", "sensors_late", "sensors_stale", "crc_errors",
                            "malformed_frames", "overruns")}, "events": ["e"] * 2000}) + "\n"

    def serve():
        conn, _ = server.accept()
        conn.recv(4096)
        conn.sendall(reply.encode())
        conn.close()

    threading.Thread(target=serve, daemon=True).start()
    read_end, write_end = os.pipe()
    proc = subprocess.Popen([sys.executable, "-m", "rtctl.cli", "ctl", "--socket", str(path), "status"],
                            stdout=write_end, stderr=subprocess.PIPE)
    os.close(write_end)
    os.close(read_end)  # the reader is gone before the reply is printed (head has what it wanted)
    err = proc.stderr.read().decode()
    assert proc.wait(timeout=30) == 0
    assert "Traceback" not in err and "BrokenPipe" not in err
    server.close()


def _status_reply(**extra) -> dict:
    return {"ok": True, "mode": "FAULT", "cycle": 5000, "plant": "cartpole", "controller": "backstepping",
            "driver": {"state": "FAULT", "state_age_s": 0.1, "faults": ["WATCHDOG"]},
            "fault": {"reason": "SENSOR missing for 50 cycles in a row", "cycle": 4321}, "reference_m": 0.0,
            "counters": {k: 0 for k in ("cycles", "sensors_missing", "sensors_late", "sensors_stale", "crc_errors",
                                        "malformed_frames", "overruns")}, **extra}


STALL = {"loop_ms": 190.25, "loop_cycle": 4300, "sensor_gap_ms": 191.0, "sensor_gap_cycle": 4321, "watchdog_ms": 60.0,
         "text": "the loop stalled 190 ms, more than the 60 ms watchdog: another real-time task ran on CPU 1, "
                 "pid 4242 (python3, FIFO 80)"}


def test_ctl_status_names_a_stall_and_its_cause():
    from rtctl.commands.ctl import format_status as _format_status

    lines = _format_status(_status_reply(stall=STALL)).splitlines()
    assert "stall        longest loop stall 190.2 ms at cycle 4300, SENSOR gap 191.0 ms at cycle 4321; " \
           "driver watchdog 60.0 ms" in lines
    assert f"stall        {STALL['text']}" in lines


def test_ctl_status_without_a_stall_sentence_or_key():
    from rtctl.commands.ctl import format_status as _format_status

    quiet = _format_status(_status_reply(stall={**STALL, "loop_ms": 1.2, "text": None})).splitlines()
    assert [line for line in quiet if line.startswith("stall")] == [
        "stall        longest loop stall 1.2 ms at cycle 4300, SENSOR gap 191.0 ms at cycle 4321; driver watchdog 60.0 ms"]
    assert not [line for line in _format_status(_status_reply()).splitlines() if line.startswith("stall")]
    assert not [line for line in _format_status(_status_reply(stall=None)).splitlines() if line.startswith("stall")]


def test_the_run_summary_shows_the_stall_too():
    from rtctl.commands.daemon import format_run as _format_run

    text = _format_run({"mode": "FAULT", "fault": {"reason": "driver watchdog", "cycle": 9}, "counters": {},
                        "stall": STALL})
    assert STALL["text"] in text and "longest loop stall 190.2 ms" in text


def test_demo_cpu_is_the_loops_cpu_and_a_cpu_not_ours_is_refused_before_any_work(tmp_path, capsys):
    from rtctl.cli import build_parser, main

    assert build_parser().parse_args(["demo", "--cpu", "1"]).cpu == 1
    assert build_parser().parse_args(["demo"]).cpu is None
    for bad in ("x", "-1", "1.5"):
        with pytest.raises(SystemExit) as exited:
            build_parser().parse_args(["demo", "--cpu", bad])
        assert exited.value.code == 2
    capsys.readouterr()
    out = tmp_path / "demo-out"
    not_ours = max(os.sched_getaffinity(0)) + 1
    assert main(["demo", "--cpu", str(not_ours), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert err == f"rtctl: error: --cpu {not_ours}: not a CPU this process may use " \
                  f"({', '.join(map(str, sorted(os.sched_getaffinity(0))))})\n"
    assert not out.exists()  # refused before any work


def test_profile_on_a_cpu_another_real_time_task_holds_is_refused_with_its_pid(tmp_path):
    """rtctl profile applies the config's real-time settings: a CPU held at that priority by
    another process is refused (exit 1, the holder named), not measured beside it. FIFO 10:
    below any loop or rig that may be running beside the test."""
    if len(os.sched_getaffinity(0)) < 2 or subprocess.run(["chrt", "-f", "1", "true"]).returncode != 0:
        pytest.skip("needs SCHED_FIFO rights and two CPUs")
    cpu = max(os.sched_getaffinity(0))
    config = tmp_path / "rig.toml"
    config.write_text(f'[rig]\nplant = "cartpole"\n[realtime]\nsched_fifo_priority = 10\ncpu_affinity = [{cpu}]\n')

    def place() -> None:
        os.sched_setaffinity(0, {cpu})
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(10))

    holder = subprocess.Popen(["sleep", "60"], preexec_fn=place)
    try:
        run = subprocess.run([sys.executable, "-m", "rtctl.cli", "profile", "--config", str(config), "--duration", "1"],
                             capture_output=True, text=True, timeout=120)
    finally:
        holder.kill()
        holder.wait()
    assert run.returncode == 1, run.stderr
    last = run.stderr.strip().splitlines()[-1]
    assert last.startswith(f"rtctl: refused: CPU {cpu} is taken: pid ") and "Traceback" not in run.stderr
    if f"pid {holder.pid} " in last:  # another process may hold it first: then that one is named
        assert f"stop pid {holder.pid}" in last


def test_a_long_run_s_summary_says_its_figures_are_of_the_newest_rows():
    from rtctl.commands.daemon import format_run as _format_run

    perf = {"cycles": 600000, "from_cycle": 3014951, "balanced_s": 600.0, "settling_s": None,
            "rms_theta_steady": 0.0118, "force_rms_steady": 0.267}
    text = _format_run({"mode": "STOPPED", "counters": {}, "performance": perf})
    assert "the figures below are of the newest 600000 cycles (from cycle 3014951)" in text
    short = _format_run({"mode": "STOPPED", "counters": {}, "performance": {**perf, "from_cycle": 0}})
    assert "newest" not in short


def test_ctl_status_while_swinging_says_the_budget_the_handover_and_the_retries():
    from rtctl.commands.ctl import format_status as _format_status

    swing = {"since_s": 2.345, "budget_s": 15.0, "handover_rad": 0.2516, "retries_left": 1}
    lines = _format_status({**_status_reply(), "mode": "SWINGING", "swing": swing}).splitlines()
    assert ("swinging     2.3 s of the 15 s budget; the law takes over within 0.25 rad of upright with the energy "
            "to reach it; 1 failed catch may swing again") in lines
    running = _format_status({**_status_reply(), "mode": "RUNNING", "swing": swing}).splitlines()
    assert not [line for line in running if line.startswith("swinging")]
    tracking = _format_status({**_status_reply(), "mode": "SWINGING",
                               "swing": {**swing, "handover_rad": 0.4, "law": "plan"}}).splitlines()
    assert any(line.startswith("swinging     2.3 s of the 15 s budget, tracking the plan; the law takes over within "
                               "0.40 rad") for line in tracking), tracking
