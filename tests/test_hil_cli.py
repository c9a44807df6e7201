"""The HIL rig's command line follows rtctl's convention: usage and configuration errors exit 2
with one line on stderr (output paths checked before the rig starts), refusals exit 1 with the
reason; its help and errors name the command it was started as."""

import subprocess
import sys

import pytest

import hil.cli
from hil.cli import build_parser, main
from firmware_protocol.bus import in_private_network_namespace as in_private_netns


def test_help_names_the_command_it_was_started_as():
    assert build_parser("rtctl hil").format_usage().startswith("usage: rtctl hil ")
    assert build_parser().format_usage().startswith("usage: python -m hil ")
    own = subprocess.run([sys.executable, "-m", "hil", "--help"], capture_output=True, text=True, timeout=60)
    assert own.returncode == 0 and own.stdout.startswith("usage: python -m hil ")
    assert "(default: 10.0)" in own.stdout and "(default: None)" not in own.stdout


def test_config_error_exits_2_with_one_line(tmp_path, capsys):
    path = tmp_path / "hil.toml"
    path.write_text("[faults]\ntx_loss_rate = 2.0\n")
    assert main(["--config", str(path)], prog="rtctl hil") == 2
    err = capsys.readouterr().err
    assert err.startswith("rtctl hil: error: ") and "faults.tx_loss_rate" in err and err.count("\n") == 1


@pytest.mark.parametrize("option", ["--truth", "--summary", "--ready-file"])
@pytest.mark.parametrize("where,needle", [("{tmp}/file/out.x", "is not a directory"), ("{tmp}", "is a directory")])
def test_output_paths_are_checked_before_the_rig_starts(tmp_path, monkeypatch, capsys, option, where, needle):
    (tmp_path / "file").write_text("")
    monkeypatch.setattr(hil.cli, "serve", lambda *a: pytest.fail("the rig started before its outputs were checked"))
    assert main([option, where.format(tmp=tmp_path)], prog="rtctl hil") == 2
    err = capsys.readouterr().err
    assert err.startswith(f"rtctl hil: error: {option}") and needle in err and err.count("\n") == 1


def test_the_configs_output_paths_are_checked_too(tmp_path, monkeypatch, capsys):
    (tmp_path / "file").write_text("")
    path = tmp_path / "hil.toml"
    path.write_text(f'[output]\nsummary = "{tmp_path}/file/rig.json"\n')
    monkeypatch.setattr(hil.cli, "serve", lambda *a: pytest.fail("the rig started before its outputs were checked"))
    assert main(["--config", str(path)]) == 2
    assert "output.summary" in capsys.readouterr().err


def test_an_output_path_in_a_new_directory_is_fine(tmp_path, monkeypatch):
    """The rig creates missing parent directories of its outputs, so those are not refused."""
    monkeypatch.setattr(hil.cli, "serve", lambda *a: 0)
    assert main(["--truth", str(tmp_path / "new" / "truth.npz")]) == 0


def test_a_refusal_exits_1_with_the_reason(capsys):
    """The default config is udp_multicast, which the rig opens only inside a private network namespace."""
    if in_private_netns():
        pytest.skip("this process is in a private network namespace: the rig would serve, not refuse")
    assert main(["--duration", "0.5", "--quiet"], prog="rtctl hil") == 1
    err = capsys.readouterr().err
    assert err.startswith("rtctl hil: error: cannot open the can transport") and "--netns" in err


@pytest.mark.parametrize("text,cpus", [("0", {0}), ("0-0", {0}), (" 0 ", {0})])
def test_cpu_takes_the_kernels_list_format(text, cpus):
    assert build_parser().parse_args(["--cpu", text]).cpu == cpus


@pytest.mark.parametrize("argv,needle", [(["--cpu", "x"], "not a CPU list"), (["--cpu", "1-0"], "not a CPU list"),
                                         (["--cpu", "4096"], "is not one this process may use"),
                                         (["--fifo", "0"], "1-99"), (["--fifo", "100"], "1-99"),
                                         (["--fifo", "high"], "1-99")])
def test_a_bad_cpu_or_priority_is_a_usage_error(argv, needle, capsys):
    with pytest.raises(SystemExit) as exited:
        main(argv, prog="rtctl hil")
    assert exited.value.code == 2 and needle in capsys.readouterr().err


def test_the_rig_serves_on_its_cpus_under_sched_fifo(tmp_path):
    """``--cpu 0 --fifo 5``: the running rig's main thread is pinned there at FIFO 5 (a low
    priority: nothing beside the test is delayed by it)."""
    import json
    import os
    import signal
    import time

    probe = subprocess.run(["chrt", "-f", "1", "true"], capture_output=True, text=True)
    if probe.returncode != 0:
        pytest.skip(f"SCHED_FIFO is not permitted here ({probe.stderr.strip()})")
    cpu = min(os.sched_getaffinity(0))
    config = tmp_path / "hil.toml"
    config.write_text(f'[transport]\nkind = "serial"\nserial_link = "{tmp_path}/tty"\n')
    ready = tmp_path / "ready.json"
    rig = subprocess.Popen([sys.executable, "-m", "hil", "-c", str(config), "--ready-file", str(ready), "--quiet",
                            "--duration", "60", "--cpu", str(cpu), "--fifo", "5"],
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 60
        while not ready.exists():
            assert rig.poll() is None, rig.stderr.read()
            assert time.monotonic() < deadline, "the rig was not ready in 60 s"
            time.sleep(0.05)
        assert json.loads(ready.read_text())["pid"] == rig.pid
        assert os.sched_getaffinity(rig.pid) == {cpu}
        assert os.sched_getscheduler(rig.pid) == os.SCHED_FIFO and os.sched_getparam(rig.pid).sched_priority == 5
    finally:
        rig.send_signal(signal.SIGTERM)
        _, err = rig.communicate(timeout=60)
    assert rig.returncode == 0 and "warning" not in err, err


def test_the_rig_leaves_sched_fifo_before_it_writes_its_results():
    """Writing the ground truth takes tens of ms: at FIFO it would hold a CPU another rig shares."""
    import os

    from hil.cli import leave_realtime

    before = os.sched_getscheduler(0), os.sched_getparam(0)
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(3))
    except PermissionError:
        pytest.skip("SCHED_FIFO is not permitted here")
    try:
        leave_realtime()
        assert os.sched_getscheduler(0) == os.SCHED_OTHER
    finally:
        os.sched_setscheduler(0, *before)


def test_a_rig_at_sched_fifo_locks_its_memory_as_the_loop_does():
    """--fifo: the rig's pages are locked (a reclaimed page would make a SENSOR wait for the disk)."""
    import os
    import subprocess
    import sys

    import pytest

    if os.geteuid() != 0:
        pytest.skip("mlockall of a whole Python process needs root or a large RLIMIT_MEMLOCK")
    code = ("from hil.cli import lock_memory; why = lock_memory(); "
            "print(why, [l for l in open('/proc/self/status') if l.startswith('VmLck')][0].split()[1])")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60).stdout.split()
    assert out[0] == "None" and int(out[1]) > 10_000  # kB: the interpreter and what it has loaded
