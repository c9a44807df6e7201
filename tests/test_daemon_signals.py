"""The daemon's start-up signals: a StartupInterrupted that Python cannot raise (it lands in
a callback from C, e.g. while Numba compiles) is dropped silently, the request kept."""

from __future__ import annotations

import contextlib
import gc
import os
import signal
import sys
import threading
import time

import pytest

from rtctl.runtime.daemon_signals import StartupInterrupted, StopSignals


class _RaisesWhenCollected:
    def __init__(self, exc: BaseException) -> None:
        self.exc = exc

    def __del__(self) -> None:  # an exception here is "unraisable": Python hands it to sys.unraisablehook
        raise self.exc


def test_an_unraisable_startup_interrupt_prints_nothing_and_others_still_reach_the_hook():
    seen = []
    previous = sys.unraisablehook
    def hook(info):
        seen.append(type(info.exc_value))

    sys.unraisablehook = hook
    signals = StopSignals().install()
    try:
        _RaisesWhenCollected(StartupInterrupted("SIGTERM"))
        gc.collect()
        assert seen == []  # dropped: the daemon stops at its next check of signals.requested
        _RaisesWhenCollected(ValueError("something else"))
        gc.collect()
        assert seen == [ValueError]  # anything else goes on to the hook that was there before
    finally:
        signals.restore()
        restored = sys.unraisablehook
        sys.unraisablehook = previous
    assert restored is hook  # restore() puts the previous hook back


def _signal_self_after(launch):
    """Wrap threading's thread launcher so SIGTERM arrives just after the new thread exists,
    while Thread.start is still inside its try block: the moment CI hit once in 20."""
    def launch_then_signal(*args, **kwargs):
        ident = launch(*args, **kwargs)
        os.kill(os.getpid(), signal.SIGTERM)  # handled at this function's next bytecode
        return ident

    return launch_then_signal


def _start_a_thread_under_sigterm(monkeypatch, signals: StopSignals, *, deferred: bool):
    launcher = "_start_new_thread"
    if not hasattr(threading, launcher):
        pytest.skip(f"this Python's threading has no {launcher} to time the signal against")
    original = getattr(threading, launcher)
    monkeypatch.setattr(threading, launcher, _signal_self_after(original))
    thread = threading.Thread(target=lambda: None, name="probe", daemon=True)
    guard = signals.deferred() if deferred else contextlib.nullcontext()
    with pytest.raises(StartupInterrupted):
        with guard:
            thread.start()
    monkeypatch.setattr(threading, launcher, original)  # only the next thread start: one signal
    deadline = time.monotonic() + 2.0
    while thread.ident is None or (thread.is_alive() and time.monotonic() < deadline):
        time.sleep(0.01)
    time.sleep(0.1)  # the thread's own end, where an orphaned _limbo entry raises
    return thread


def _unraisables(monkeypatch):
    seen = []
    monkeypatch.setattr(sys, "unraisablehook", lambda info: seen.append(info.exc_value))
    return seen


def test_sigterm_inside_thread_start_without_deferral_no_longer_orphans_the_thread(monkeypatch, capsys):
    """The failure the deferral was made for: when StartupInterrupted was an Exception, the
    handler's raise inside Thread.start ran its ``except Exception`` clean-up, and the started
    thread died with a KeyError traceback. As a BaseException it passes that clean-up by."""
    seen = _unraisables(monkeypatch)
    signals = StopSignals().install()
    try:
        thread = _start_a_thread_under_sigterm(monkeypatch, signals, deferred=False)
    finally:
        signals.restore()
    assert seen == [] and not thread.is_alive()
    assert "ignored after the interrupted start-up" not in capsys.readouterr().err  # nothing failed at all


def test_an_interrupt_inside_a_library_s_except_exception_is_not_swallowed_or_converted(monkeypatch):
    """cantools' loader tries each format under ``except Exception`` and raises its own error:
    a SIGTERM while it parsed the rig's DBC ended the daemon with
    ``UnsupportedDatabaseFormatError: DBC: "SIGTERM"`` and a traceback (once in 20 in CI)."""
    from pathlib import Path

    import cantools
    from cantools.database.can.formats import dbc

    parse = dbc.load_string

    def parse_under_sigterm(*args, **kwargs):
        os.kill(os.getpid(), signal.SIGTERM)  # handled at this function's next bytecode
        return parse(*args, **kwargs)

    monkeypatch.setattr(dbc, "load_string", parse_under_sigterm)
    text = (Path(__file__).parent.parent / "firmware_protocol" / "rig.dbc").read_text()
    signals = StopSignals().install()
    try:
        with pytest.raises(StartupInterrupted):
            cantools.database.load_string(text, database_format="dbc")
    finally:
        signals.restore()
    assert signals.interrupted and signals.signal_name == "SIGTERM"


def test_after_an_interrupted_start_up_a_destructor_s_failure_is_one_line_without_traceback(capsys):
    """An object the interrupt cut in half may fail in its destructor later (llvmlite's, once
    in CI): after the interrupt, one line names it; before, it goes to the previous hook."""
    seen = []
    previous = sys.unraisablehook
    sys.unraisablehook = lambda info: seen.append(type(info.exc_value))
    signals = StopSignals().install()
    try:
        with pytest.raises(StartupInterrupted):
            os.kill(os.getpid(), signal.SIGTERM)
            time.sleep(0.5)  # the handler raises at the next bytecode
        _RaisesWhenCollected(ValueError("half-built"))
        gc.collect()
    finally:
        signals.restore()
        sys.unraisablehook = previous
    assert seen == []
    err = capsys.readouterr().err
    assert "ignored after the interrupted start-up: ValueError in _RaisesWhenCollected.__del__" in err
    assert "Traceback" not in err


def test_sigterm_inside_a_deferred_thread_start_ends_start_up_after_it_cleanly(monkeypatch):
    seen = _unraisables(monkeypatch)
    signals = StopSignals().install()
    try:
        thread = _start_a_thread_under_sigterm(monkeypatch, signals, deferred=True)
    finally:
        signals.restore()
    assert seen == []
    assert not thread.is_alive()
    assert signals.requested.is_set() and signals.signal_name == "SIGTERM"


def test_a_deferred_step_runs_to_its_end_and_the_interrupt_comes_at_the_outermost_end():
    signals = StopSignals().install()
    reached = []
    try:
        with pytest.raises(StartupInterrupted):
            with signals.deferred():
                with signals.deferred():
                    os.kill(os.getpid(), signal.SIGTERM)
                    reached.append("inner")
                reached.append("outer")  # the inner end does not raise: the outer step is not done
            reached.append("after")
    finally:
        signals.restore()
    assert reached == ["inner", "outer"]


def test_after_the_wire_a_deferred_step_does_not_raise_the_request_stays():
    signals = StopSignals().install()
    try:
        signals.on_wire = True
        with signals.deferred():
            os.kill(os.getpid(), signal.SIGTERM)
            time.sleep(0.01)
    finally:
        signals.restore()
    assert signals.requested.is_set()


_NESTED_AT_EVERY_INSTRUCTION = r"""
import signal, sys
from rtctl.runtime.daemon_signals import StopSignals

signals = StopSignals()
signals.on_wire = True  # past start-up: a stop signal only requests the safe stop
inside = [False]
landed = [0]

def second_signal_here(frame, event, arg):
    # CPython runs a Python signal handler between any two instructions of the main thread,
    # the running handler's included: this lands a second one at each of them in turn.
    frame.f_trace_opcodes = True
    if event == "opcode" and not inside[0]:
        inside[0] = True
        try:
            signals._handle(signal.SIGINT, None)
        finally:
            inside[0] = False
        landed[0] += 1
    return second_signal_here

sys.settrace(second_signal_here)
signals._handle(signal.SIGTERM, None)
sys.settrace(None)
print(landed[0], signals.requested.is_set(), signals.signal_name)
"""


def test_a_second_stop_signal_at_any_instruction_of_the_first_handler_returns():
    """Two SIGTERMs microseconds apart once hung the daemon for good: the second handler
    ran inside the first's ``threading.Event.set`` and waited for the lock its own thread
    held. Here a second handler lands at every instruction of the first, deterministically
    (in a child: a deadlock would hang it, and the timeout says so)."""
    import subprocess

    try:
        done = subprocess.run([sys.executable, "-c", _NESTED_AT_EVERY_INSTRUCTION], capture_output=True,
                              text=True, timeout=20)
    except subprocess.TimeoutExpired:
        pytest.fail("a stop signal landing inside the first one's handler deadlocked the main thread")
    assert done.returncode == 0, done.stderr
    landed, requested, name = done.stdout.split()
    assert int(landed) >= 5  # the handler's instructions were each interrupted
    assert requested == "True" and name in ("SIGTERM", "SIGINT")


def test_the_stop_flag_waits_up_to_its_timeout_and_sees_a_set_at_once():
    from rtctl.runtime.daemon_signals import SignalFlag

    flag = SignalFlag()
    t0 = time.monotonic()
    assert flag.wait(0.12) is False
    assert time.monotonic() - t0 >= 0.12
    threading.Timer(0.05, flag.set).start()
    t0 = time.monotonic()
    assert flag.wait(5.0) is True
    assert time.monotonic() - t0 < 4.0
