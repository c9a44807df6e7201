"""The daemon's signals, in a module that imports nothing heavy.

The rule, for every signal whose default action would end the process:

- SIGTERM, SIGINT, SIGHUP, SIGQUIT: the safe stop (force 0, driver disabled, telemetry
  and summary written, exit 0). SIGHUP is what a closing terminal sends to a daemon
  started by hand. The daemon cannot reload its config while it owns a rig, so the unit
  offers no ``ExecReload`` and systemd refuses ``systemctl reload``; a new config
  takes ``systemctl restart``.
- SIGUSR1, SIGUSR2: ignored, and said in the events (nothing in the daemon uses them).
- SIGPIPE: ignored; a write to a closed peer fails with EPIPE where it is made.

``rtctl daemon`` installs these handlers before it imports numpy, numba or its config
(the CLI's first act), so a stop signal at any moment of start-up ends it cleanly:
before the link is open the handler raises :class:`StartupInterrupted` where the daemon
is; after, it only sets :attr:`StopSignals.requested`, which every step (the handshake,
ENABLE, each cycle) checks.
"""

from __future__ import annotations

import contextlib
import signal
import sys
import time
from typing import Any, Callable, Iterator

STOP_SIGNALS: tuple[signal.Signals, ...] = (signal.SIGTERM, signal.SIGINT, signal.SIGHUP, signal.SIGQUIT)
NOTED_SIGNALS: tuple[signal.Signals, ...] = (signal.SIGUSR1, signal.SIGUSR2)  # ignored, said in the events
IGNORED_SIGNALS: tuple[signal.Signals, ...] = (signal.SIGPIPE,)


class StartupInterrupted(BaseException):
    """SIGTERM/SIGINT before the daemon touched the driver: start-up ends here, cleanly.

    A BaseException, as KeyboardInterrupt is: the handler raises it wherever start-up is,
    inside libraries too, and an ``except Exception`` there must not swallow or convert it
    (cantools' DBC loader turned one into ``UnsupportedDatabaseFormatError: DBC: "SIGTERM"``,
    and the daemon exited 1 with a traceback; seen once in 20 random SIGTERMs in CI)."""


class SignalFlag:
    """A request a signal handler may set at any instant, as often as signals come.

    ``threading.Event`` is not that: its ``set`` holds a lock, and a second signal that
    lands while the first handler holds it runs the handler again on the same thread,
    which then waits for itself forever. Two SIGTERMs microseconds apart hung the daemon
    that way in CI. A plain attribute takes no lock."""

    __slots__ = ("_set",)

    def __init__(self) -> None:
        self._set = False

    def set(self) -> None:
        self._set = True

    def is_set(self) -> bool:
        return self._set

    def wait(self, timeout_s: float, poll_s: float = 0.05) -> bool:
        """Whether the flag is set, waiting up to ``timeout_s`` (polled: no lock to wake by)."""
        end = time.monotonic() + timeout_s
        while not self._set:
            left = end - time.monotonic()
            if left <= 0:
                return False
            time.sleep(min(poll_s, left))
        return True


class StopSignals:
    """The stop signals: before the link is open they end start-up at once (raise
    :class:`StartupInterrupted`), after that they only request a safe stop. The noted
    ones are counted in :attr:`ignored` for the daemon to say."""

    def __init__(self) -> None:
        self.requested = SignalFlag()
        self.signal_name = ""
        self.on_wire = False
        self.previous: dict[int, Any] = {}
        self._deferring = 0
        self.interrupted = False  # a StartupInterrupted was raised: start-up is being abandoned
        self._unraisable: Callable[[Any], object] = sys.unraisablehook
        self.ignored: list[str] = []  # noted signals not yet said (appended by the handler)

    def install(self) -> "StopSignals":
        for s in STOP_SIGNALS:
            self.previous[s] = signal.signal(s, self._handle)
        for s in NOTED_SIGNALS:
            self.previous[s] = signal.signal(s, self._note)
        for s in IGNORED_SIGNALS:
            self.previous[s] = signal.signal(s, signal.SIG_IGN)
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

    def _note(self, signum: int, frame: object) -> None:  # noqa: ARG002 - signal handler signature
        self.ignored.append(signal.Signals(signum).name)

    def take_ignored(self) -> list[str]:
        """The noted signals since the last call (for the daemon's events)."""
        taken = []
        while self.ignored:  # pop by pop: a signal handled in between is kept, not lost
            taken.append(self.ignored.pop(0))
        return taken

    def _handle(self, signum: int, frame: object) -> None:  # noqa: ARG002 - signal handler signature
        # Anything here may run again, nested, at any instruction (the next signal): flags only.
        first = not self.requested.is_set()
        self.signal_name = self.signal_name or signal.Signals(signum).name
        self.requested.set()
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
