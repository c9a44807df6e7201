"""``rtctl ctl`` is cheap (issue 31, item 6): the socket comes from the TOML by tomllib alone,
resolved as the validated configuration resolves it, and a status call imports no codec,
pydantic, numpy, python-can or Numba. Timing is printed by ``rtctl bench ctl``, not asserted."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from rtctl.config import DaemonSection, load_config
from rtctl.ctl_bench import rtctl_command, status_server
from rtctl.runtime.ctl import DEFAULT_SOCKET, CtlConfigError, socket_from_config

# the heavy packages, and the two (plants, firmware_protocol) that would bring them or the full parser
HEAVY = ("pydantic", "cantools", "can", "numpy", "numba", "serial", "scipy", "sympy", "firmware_protocol", "plants")
EXAMPLES = Path(__file__).resolve().parent.parent / "rtctl" / "examples"


def test_the_default_socket_is_the_configs():
    assert DEFAULT_SOCKET == DaemonSection().socket


def test_the_bench_default_is_the_one_help_shows():
    from rtctl.commands.bench import CTL_BENCH_CALLS
    from rtctl.ctl_bench import DEFAULT_CALLS

    assert CTL_BENCH_CALLS == DEFAULT_CALLS


@pytest.mark.parametrize("socket_line", [None, 'socket = "ctl.sock"', 'socket = "run/../here/ctl.sock"',
                                         'socket = "/tmp/abs/ctl.sock"', 'socket = "~/rtctl.sock"'])
def test_the_socket_is_resolved_as_load_config_resolves_it(tmp_path, monkeypatch, socket_line):
    """Absent key, relative (against the file's directory, not the working directory),
    absolute and ~: the same path as the full configuration gives."""
    monkeypatch.chdir(tmp_path)
    (tmp_path / "conf").mkdir()
    config = tmp_path / "conf" / "rig.toml"
    config.write_text('[rig]\nplant = "cartpole"\n' + ("" if socket_line is None else f"\n[daemon]\n{socket_line}\n"))
    relative = Path("conf") / "rig.toml"  # named from the working directory, as a user types it
    assert socket_from_config(relative) == load_config(relative).daemon.socket


@pytest.mark.parametrize("example", sorted(p.name for p in EXAMPLES.glob("*.toml")))
def test_every_shipped_example_gives_the_same_socket(example):
    assert socket_from_config(EXAMPLES / example) == load_config(EXAMPLES / example).daemon.socket


@pytest.mark.parametrize("text, needle", [("[daemon\nsocket = 1", "not valid TOML"),
                                          ("[daemon]\nsocket = 5\n", "daemon.socket must be a string"),
                                          ("daemon = 3\n", "[daemon] must be a table"),
                                          ('[daemon]\nsocket = ""\n', "daemon.socket is empty")])
def test_a_malformed_config_is_one_line_naming_the_file_exit_2(tmp_path, text, needle):
    config = tmp_path / "bad.toml"
    config.write_text(text)
    with pytest.raises(CtlConfigError, match=needle.replace("[", r"\[")):
        socket_from_config(config)
    out = subprocess.run([*rtctl_command(), "ctl", "--config", str(config), "status"], capture_output=True,
                         text=True, timeout=60)
    assert out.returncode == 2 and out.stdout == ""
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("rtctl: error: ") and str(config) in lines[0] \
        and needle in lines[0], out.stderr


def test_a_missing_config_is_named_too(tmp_path):
    out = subprocess.run([*rtctl_command(), "ctl", "--config", str(tmp_path / "none.toml"), "status"],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 2 and out.stderr.strip() == f"rtctl: error: config file {str(tmp_path / 'none.toml')!r} " \
                                                         f"not found"


def _imported(stderr: str) -> set[str]:
    """Top-level packages a ``-X importtime`` trace names."""
    names = set()
    for line in stderr.splitlines():
        if line.startswith("import time:") and "|" in line:
            names.add(line.rsplit("|", 1)[1].strip().split(".")[0])
    return names


def test_a_status_call_imports_nothing_heavy(tmp_path):
    """The console script, ``--config`` with a relative socket, against the daemon's own
    control socket server: it answers, and the child imported none of the heavy packages."""
    config = tmp_path / "rig.toml"
    config.write_text('[rig]\nplant = "cartpole"\n\n[daemon]\nsocket = "d.sock"\n')
    with status_server(tmp_path / "d.sock"):
        cmd = rtctl_command()  # the console script, traced: python -X importtime SCRIPT ...
        traced = [sys.executable, "-X", "importtime", *(cmd[1:] if cmd[0] == sys.executable else cmd)]
        out = subprocess.run([*traced, "ctl", "--config", str(config), "status"], capture_output=True, text=True,
                             timeout=60, cwd=os.sep)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.startswith("mode         RUNNING at cycle 12345 (cartpole, backstepping)"), out.stdout
    imported = _imported(out.stderr)
    assert "rtctl" in imported and "tomllib" in imported  # the trace is the child's, and it read the TOML
    assert not imported & set(HEAVY), f"a status call imported {sorted(imported & set(HEAVY))}"


def test_a_setpoint_that_is_not_finite_is_refused_before_sending(tmp_path):
    from rtctl.runtime.ctl import parse_setpoint

    for text in ("x=nan", "inf", "x=-inf"):
        with pytest.raises(ValueError, match="not a finite number"):
            parse_setpoint(text)
    assert parse_setpoint("x=0.1") == ("x", 0.1)
