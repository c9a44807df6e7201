"""The daemon's start-up signals: a StartupInterrupted that Python cannot raise (it lands in
a callback from C, e.g. while Numba compiles) is dropped silently, the request kept."""

from __future__ import annotations

import gc
import sys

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
