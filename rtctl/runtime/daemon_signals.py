"""SIGTERM/SIGINT for the daemon's start-up, in a module that imports nothing heavy.

``rtctl daemon`` installs these handlers before it imports numpy, numba or its config
(the CLI's first act), so a signal at any moment of start-up ends it cleanly: before
the link is open the handler raises :class:`StartupInterrupted` where the daemon is;
after, it only sets :attr:`StopSignals.requested`, which every step (the handshake,
ENABLE, each cycle) checks.
"""

from __future__ import annotations

import contextlib
import signal
import sys
import threading
from typing import Any, Callable, Iterator


class StartupInterrupted(BaseException):
    """SIGTERM/SIGINT before the daemon touched the driver: start-up ends here, cleanly.

    A BaseException, as KeyboardInterrupt is: the handler raises it wherever start-up is,
    inside libraries too, and an ``except Exception`` there must not swallow or convert it
    (cantools' DBC loader turned one into ``UnsupportedDatabaseFormatError: DBC: "SIGTERM"``,
    and the daemon exited 1 with a traceback; seen once in 20 random SIGTERMs in CI)."""


class StopSignals:
    """SIGTERM/SIGINT: before the link is open they end start-up at once (raise
    :class:`StartupInterrupted`), after that they only request a safe stop."""

    def __init__(self) -> None:
        self.requested = threading.Event()
        self.signal_name = ""
        self.on_wire = False
        self.previous: dict[int, Any] = {}
        self._deferring = 0
        self.interrupted = False  # a StartupInterrupted was raised: start-up is being abandoned
        self._unraisable: Callable[[Any], object] = sys.unraisablehook

    def install(self) -> "StopSignals":
        for s in (signal.SIGTERM, signal.SIGINT):
            self.previous[s] = signal.signal(s, self._handle)
        self._unraisable = sys.unraisablehook
        sys.unraisablehook = self._unraisable_hook
        return self

    def _unraisable_hook(self, info: Any) -> None:
        # A signal that lands in a callback from C (Numba compiling: llvmlite's object-cache
        # notify) raises where Python can only print "Exception ignored" and a traceback.
        # Nothing is lost: the request stays set and start-up stops at its next check, so
        # this one is dropped silently; every other unraisable goes to the previous hook.
        if isinstance(info.exc_value, StartupInterrupted):
            return
        if self.interrupted:
            # A library object the interrupt cut in half fails later in its destructor (llvmlite's
            # ObjectRef.__del__: "ArgumentError ... _as_parameter_", seen once in CI). Start-up is
            # over and nothing was sent: one line says so, without the traceback.
            where = getattr(info.object, "__qualname__", type(info.object).__name__)
            print(f"rtctl daemon: ignored after the interrupted start-up: {type(info.exc_value).__name__} in "
                  f"{where}", file=sys.stderr)
            return
        self._unraisable(info)

    def _handle(self, signum: int, frame: object) -> None:  # noqa: ARG002 - signal handler signature
        first = not self.requested.is_set()
        self.requested.set()
        self.signal_name = self.signal_name or signal.Signals(signum).name
        if first and not self.on_wire and not self._deferring:
            # Only the first: a second signal must not interrupt the shutdown the first began.
            self.on_wire = True
            self.interrupted = True
            raise StartupInterrupted(self.signal_name)

    @contextlib.contextmanager
    def deferred(self) -> Iterator[None]:
        """A step a raise must not cut in half (starting a thread, taking the lock): a signal
        inside only sets the request, and start-up ends at the step's end instead.

        Why: a raise inside a step leaves it half done (a thread started but not recorded, a
        lock half taken). When StartupInterrupted was an Exception, ``threading.Thread.start``'s
        ``except Exception`` clean-up then dropped the running thread from ``threading._limbo``,
        and the thread died with a ``KeyError`` traceback (once in 20 random SIGTERMs in CI)."""
        self._deferring += 1
        try:
            yield
        finally:
            self._deferring -= 1
        if self.requested.is_set() and not self.on_wire and not self._deferring:
            self.on_wire = True
            self.interrupted = True
            raise StartupInterrupted(self.signal_name)

    def restore(self) -> None:
        for s, handler in self.previous.items():
            signal.signal(s, handler)
        if self.previous:
            sys.unraisablehook = self._unraisable


def install_stop_signals() -> StopSignals:
    """The first thing ``rtctl daemon`` does (before numpy, numba or the config)."""
    return StopSignals().install()
