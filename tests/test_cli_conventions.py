"""One convention across commands (issue 14, item 4): usage and configuration errors exit 2
with one line on stderr, refusals exit 1 with the reason on stderr; output paths are checked
before the work; --help shows the defaults; ``rtctl --version``; ``rtctl hil`` says so."""

import argparse
import subprocess
import sys
from importlib.metadata import version

import pytest

from rtctl.cli import build_parser, main


def run(*argv, timeout=60):
    return subprocess.run([sys.executable, "-m", "rtctl.cli", *argv], capture_output=True, text=True, timeout=timeout)


def test_version(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["--version"])
    assert exc.value.code == 0
    assert capsys.readouterr().out.strip() == f"rtctl {version('rtctl')}"


def sub_parsers() -> dict[str, argparse.ArgumentParser]:
    parser = build_parser()
    action = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return dict(action.choices)


@pytest.mark.parametrize("name", ["sim", "tune", "report", "daemon", "ctl", "plot", "profile", "bench"])
def test_help_shows_every_default(name):
    parser = sub_parsers()[name]
    text = parser.format_help()
    for action in parser._actions:
        if action.option_strings and action.nargs != 0 and action.default not in (None, argparse.SUPPRESS):
            help_text = parser._get_formatter()._expand_help(action) if action.help else ""
            assert "default" in help_text.lower(), f"rtctl {name} {action.option_strings[0]}: no default in its help"
    assert "(default: None)" not in text and "(default: False)" not in text


def test_hil_help_says_rtctl_hil_when_started_so():
    out = run("hil", "--help")
    assert out.returncode == 0 and out.stdout.startswith("usage: rtctl hil ")
    assert "python -m hil [" not in out.stdout
    assert "(default: 10.0)" in out.stdout  # --bench-seconds: the defaults are shown here too
    own = subprocess.run([sys.executable, "-m", "hil", "--help"], capture_output=True, text=True, timeout=60)
    assert own.returncode == 0 and own.stdout.startswith("usage: python -m hil ")


def test_hil_usage_error_says_rtctl_hil(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["hil", "--no-such-option"])
    assert exc.value.code == 2
    assert "rtctl hil: error: unrecognized arguments: --no-such-option" in capsys.readouterr().err


def test_hil_errors_say_rtctl_hil(tmp_path, capsys):
    (tmp_path / "file").write_text("")
    assert main(["hil", "--truth", str(tmp_path / "file" / "t.npz")]) == 2
    assert capsys.readouterr().err.startswith("rtctl hil: error: --truth")


def test_bad_usage_is_exit_2_on_stderr_for_every_offline_command():
    for argv, needle in ((["sim", "--rate", "0"], "must be > 0"),
                         (["plot"], "required"),
                         (["bench", "kernel", "--plants", "nope"], "unknown plant 'nope'"),
                         (["bench", "startup", "--repeats", "0"], "--repeats must be at least 1"),
                         ([], "usage: rtctl")):
        out = run(*argv)
        assert out.returncode == 2, argv
        assert needle in out.stderr and "Traceback" not in out.stderr and out.stdout == "", argv


def test_building_the_parser_imports_nothing_heavy():
    """The daemon builds the parser with its stop signals already armed: a heavy import there
    (scipy, sympy, Numba) would stretch the window in which a SIGTERM lands mid-import."""
    import subprocess
    import sys

    code = ("import sys; from rtctl.cli import build_parser; build_parser(); "
            "print(' '.join(m for m in ('scipy', 'sympy', 'numba', 'casadi', 'matplotlib') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.strip()
    assert out == "", f"building the parser imported {out}"
