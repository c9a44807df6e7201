"""The daemon's log and event record: Python logging at levels journald files as
priorities, written by a thread of its own so that no caller ever waits on it.

Every line the daemon says goes through :meth:`DaemonLog.log` from whatever thread
says it (the loop's included): it is queued (bounded; a full queue drops the line and
counts it) and a listener thread writes it to stderr through the ``rtctl.daemon``
logger, and, when the line is an event, appends the event to the run's
``events.jsonl`` (one strict-JSON object per line, flushed each time). A full pipe to
journald, or a slow disk, then holds up only that thread.

Under systemd (stderr is the journal stream named by ``$JOURNAL_STREAM``) each line
starts with its syslog priority, ``<3>`` for an error, which journald strips and files:
``journalctl -u rtctl -p err`` lists every fault. Elsewhere the lines are plain.
"""

from __future__ import annotations

import logging
import os
import queue
import sys
import threading
from pathlib import Path
from typing import Any, Callable, TextIO

from ..jsonout import strict_dumps

LOGGER_NAME = "rtctl.daemon"
QUEUE_LINES = 10_000
EVENTS_FILE = "events.jsonl"

# logging level -> syslog priority (sd-daemon(3): <3> err, <4> warning, <6> info, <7> debug)
_PRIORITY = {logging.CRITICAL: 2, logging.ERROR: 3, logging.WARNING: 4, logging.INFO: 6, logging.DEBUG: 7}


def under_journald(stream: TextIO) -> bool:
    """True when ``stream`` is the journal stream systemd connected (``$JOURNAL_STREAM``
    is "device:inode" of it), so priority prefixes are understood."""
    expected = os.environ.get("JOURNAL_STREAM", "")
    try:
        st = os.fstat(stream.fileno())
    except (AttributeError, OSError, ValueError):
        return False
    return expected == f"{st.st_dev}:{st.st_ino}"


class JournalFormatter(logging.Formatter):
    """The line as said, preceded by ``<priority>`` when journald reads it."""

    def __init__(self, journald: bool) -> None:
        super().__init__()
        self.journald = journald

    def format(self, record: logging.LogRecord) -> str:
        text = record.getMessage()
        if not self.journald:
            return text
        return f"<{_PRIORITY.get(record.levelno, 6)}>{text}"


class _StderrHandler(logging.Handler):
    """Writes to whatever ``sys.stderr`` is now (a test may have replaced it)."""

    def emit(self, record: logging.LogRecord) -> None:
        try:
            stream = sys.stderr
            formatter = self.formatter
            if isinstance(formatter, JournalFormatter):
                formatter.journald = under_journald(stream)
            stream.write(self.format(record) + "\n")
            stream.flush()
        except (OSError, ValueError):
            pass  # stderr gone (its reader died): the event file still has the record


def daemon_logger() -> logging.Logger:
    """The ``rtctl.daemon`` logger, with its stderr handler the first time."""
    logger = logging.getLogger(LOGGER_NAME)
    if not logger.handlers:
        handler = _StderrHandler()
        handler.setFormatter(JournalFormatter(journald=False))
        logger.addHandler(handler)
        logger.setLevel(logging.DEBUG)
        logger.propagate = False
    return logger


class DaemonLog:
    """A bounded queue of (level, line, event) and the thread that writes them.

    ``say`` replaces the logger as the sink of the lines (tests collect them);
    ``on_error(reason)`` is called once if the event file cannot be written (the daemon
    trips: a record that silently stops is not a record); ``on_start`` runs first in the
    thread (the daemon demotes it off the loop's CPU)."""

    def __init__(self, say: Callable[[str], None] | None = None, *,
                 on_error: Callable[[str], None] = lambda reason: None,
                 on_start: Callable[[], None] = lambda: None) -> None:
        self._say = say
        self._on_error = on_error
        self._on_start = on_start
        self._queue: queue.Queue = queue.Queue(QUEUE_LINES)
        self._events_path: Path | None = None
        self._events: Any = None
        self._failed = False
        self._thread: threading.Thread | None = None
        self.dropped = 0
        self.written_events = 0

    # -- any thread ---------------------------------------------------------------------
    def log(self, level: int, line: str, event: dict[str, Any] | None = None) -> None:
        """Queue one line (and its event record); never blocks."""
        try:
            self._queue.put_nowait((level, line, event))
        except queue.Full:
            self.dropped += 1

    # -- the daemon's life cycle ----------------------------------------------------------
    def open_events(self, path: Path) -> None:
        """Append every later event to ``path`` (the run directory's events.jsonl)."""
        self._queue.put(("open", path, None))

    def start(self) -> None:
        if self._thread is None:
            self._thread = threading.Thread(target=self._run, name="rtctl-log", daemon=True)
            self._thread.start()

    def close(self, timeout_s: float = 5.0) -> None:
        """Write what is queued, then stop (in this thread if the writer never started)."""
        if self._thread is not None and self._thread.is_alive():
            try:
                self._queue.put(None, timeout=timeout_s)
            except queue.Full:
                pass
            self._thread.join(timeout_s)
        else:
            self._drain(until_empty=True)
        self._close_file()

    # -- the writer thread ------------------------------------------------------------------
    def _run(self) -> None:
        self._on_start()
        self._drain()

    def _drain(self, until_empty: bool = False) -> None:
        while True:
            try:
                item = self._queue.get_nowait() if until_empty else self._queue.get()
            except queue.Empty:
                return
            if item is None:
                return
            level, line, event = item
            if level == "open":
                self._open(line)
                continue
            if event is not None:
                self._append(event)
            if self._say is not None:
                self._say(line)
            else:
                daemon_logger().log(level, line)

    def _open(self, path: Path) -> None:
        self._close_file()
        try:
            self._events = open(path, "a", encoding="utf-8")  # noqa: SIM115 - kept open for the run
            self._events_path = path
        except OSError as exc:
            self._fail(f"cannot open {path}: {exc.strerror or exc}")

    def _append(self, event: dict[str, Any]) -> None:
        if self._events is None or self._failed:
            return
        try:
            self._events.write(strict_dumps(event, default=str) + "\n")
            self._events.flush()
            self.written_events += 1
        except (OSError, ValueError) as exc:
            self._fail(f"cannot write {self._events_path}: {getattr(exc, 'strerror', None) or exc}")

    def _fail(self, reason: str) -> None:
        if not self._failed:
            self._failed = True
            self._on_error(f"events: {reason}")

    def _close_file(self) -> None:
        if self._events is not None:
            try:
                self._events.close()
            except OSError:
                pass
            self._events = None
