"""The daemon's control socket: one JSON object per line each way, served so that no
client, however many or however hostile, can hold up the control loop.

Why it is built this way (a hostile test of the first version: 200 idle connections
tripped the driver's watchdog, a 10 MB request line made a 20-28 ms cycle):

* one thread for every connection (asyncio), not a thread per connection: a thread
  made by the SCHED_FIFO loop process inherits its priority, and under mlockall its
  8 MB stack is locked; this one thread demotes itself to SCHED_OTHER, off the loop's
  CPUs, before it serves anything;
* bounded: at most ``max_clients`` connections (the next gets an error reply and is
  closed), request lines of at most :data:`MAX_LINE` bytes (asyncio's reader limit),
  an idle timeout per connection, and a global rate of requests (the socket thread
  shares the interpreter lock with the loop: what it does, it does briefly);
* every request gets a reply, errors included: a line that is not JSON, JSON that is
  not an object, an unknown command.

The replies are worked out by the daemon (``handler(request, peer) -> reply``, the peer
the kernel's credentials of the client: pid, uid, gid), called from this thread: it
reads the loop's state and queues commands for the loop's thread.
"""

from __future__ import annotations

import asyncio
import json
import os
import socket
import stat
import struct
import threading
import time
from pathlib import Path
from typing import Any, Awaitable, Callable

from ..jsonout import strict_dumps

MAX_LINE = 64 * 1024          # bytes in one request line
FIRST_LINE_TIMEOUT_S = 2.0    # a new connection must say something soon (idle ones would hold the slots)
IDLE_TIMEOUT_S = 30.0         # between requests of a connection
REQUESTS_PER_S = 200.0        # every connection together
BURST = 50
PATH_CHECK_S = 0.5            # how often the socket thread checks its file is still there


class SocketPathError(RuntimeError):
    """The control socket's path cannot be used (taken by another file, no directory)."""


class SocketTaken(RuntimeError):
    """Another daemon is listening on the control socket."""


MAX_SOCKET_PATH_BYTES = 107  # sockaddr_un.sun_path is 108 bytes on Linux, its last one the terminating NUL


def peer_credentials(sock: Any) -> dict[str, int] | None:
    """The connected client's pid, uid and gid (SO_PEERCRED), None where the kernel gives none."""
    try:
        pid, uid, gid = struct.unpack("3i", sock.getsockopt(socket.SOL_SOCKET, socket.SO_PEERCRED,
                                                            struct.calcsize("3i")))
    except (AttributeError, OSError):
        return None
    return {"pid": pid, "uid": uid, "gid": gid}


def prepare_socket_path(path: Path) -> None:
    """Make the socket's directory if needed, and remove a stale socket left there by a
    daemon that died; refuse (SocketPathError, one line) anything else at the path, and a
    path longer than a Unix socket's address holds, before anything is made."""
    length = len(os.fsencode(path))
    if length > MAX_SOCKET_PATH_BYTES:
        raise SocketPathError(f"{path} is {length} bytes long; a Unix socket's path holds at most "
                              f"{MAX_SOCKET_PATH_BYTES} (choose a shorter one, e.g. /run/rtctl/rig.sock)")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except FileExistsError:
        raise SocketPathError(f"cannot create the socket directory {path.parent}: a file of that name is in the way") \
            from None
    except PermissionError:
        raise SocketPathError(f"cannot create the socket directory {path.parent}: permission denied (set "
                              f"daemon.socket to a path you can write, or run under the systemd unit, which "
                              f"creates /run/rtctl)") from None
    if not os.access(path.parent, os.W_OK | os.X_OK):
        raise SocketPathError(f"cannot create the socket in {path.parent}: permission denied (set daemon.socket to "
                              f"a path you can write)")
    try:
        mode = path.lstat().st_mode
    except FileNotFoundError:
        return
    if not stat.S_ISSOCK(mode):
        raise SocketPathError(f"{path} exists and is not a socket: refusing to remove it (set daemon.socket to "
                              f"another path, or remove the file yourself)")
    probe = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    try:
        probe.connect(str(path))
    except OSError:
        path.unlink()  # a stale socket of a daemon that died
    else:
        raise SocketTaken(f"another daemon is listening on {path}")
    finally:
        probe.close()


class _RateLimit:
    """Token bucket shared by every connection."""

    def __init__(self, rate: float, burst: int) -> None:
        self.rate, self.burst = rate, float(burst)
        self.tokens = float(burst)
        self.stamp = time.monotonic()

    async def take(self) -> None:
        while True:
            now = time.monotonic()
            self.tokens = min(self.burst, self.tokens + (now - self.stamp) * self.rate)
            self.stamp = now
            if self.tokens >= 1.0:
                self.tokens -= 1.0
                return
            await asyncio.sleep((1.0 - self.tokens) / self.rate)


def _reply_bytes(reply: dict[str, Any]) -> bytes:
    return (strict_dumps(reply, default=str) + "\n").encode()


class ControlServer:
    """Serves ``handler`` on a Unix socket from a thread of its own (``start``/``close``)."""

    def __init__(self, path: str | Path,
                 handler: Callable[[dict[str, Any], dict[str, int] | None], Awaitable[dict[str, Any]]], *,
                 mode: int = 0o660, max_clients: int = 8, on_thread_start: Callable[[], None] | None = None,
                 on_failure: Callable[[str], None] | None = None) -> None:
        self.path = Path(path)
        self.handler = handler
        self.mode = mode
        self.max_clients = max_clients
        self.on_thread_start = on_thread_start
        self.on_failure = on_failure
        self.clients = 0
        self.refused = 0
        self.requests = 0
        self._loop: asyncio.AbstractEventLoop | None = None
        self._server: asyncio.AbstractServer | None = None
        self._thread: threading.Thread | None = None
        self._ready = threading.Event()
        self._closing = False
        self._error: BaseException | None = None
        self._limit = _RateLimit(REQUESTS_PER_S, BURST)
        self._identity: tuple[int, int] | None = None  # (st_dev, st_ino) of the file we bound
        self._path_lost = False

    # -- life cycle ----------------------------------------------------------------------
    def start(self) -> None:
        """Bind the socket (the path must have been prepared) and serve in a thread;
        returns once the socket accepts connections (OSError if it could not bind)."""
        self._thread = threading.Thread(target=self._run, name="rtctl-ctl", daemon=True)
        self._thread.start()
        self._ready.wait(10.0)
        if self._error is not None:
            raise self._error
        if not self._ready.is_set():
            raise OSError(f"the control socket {self.path} did not come up within 10 s")

    def _run(self) -> None:
        if self.on_thread_start is not None:
            self.on_thread_start()
        loop = asyncio.new_event_loop()
        self._loop = loop
        try:
            self._server = loop.run_until_complete(
                asyncio.start_unix_server(self._serve, path=str(self.path), limit=MAX_LINE, backlog=64))
            st = self.path.lstat()
            self._identity = (st.st_dev, st.st_ino)  # before chmod: a failed chmod still removes it
            os.chmod(self.path, self.mode)
        except BaseException as exc:  # noqa: BLE001 - handed to start()'s caller
            self._error = exc
            self._ready.set()
            loop.close()
            return
        self._ready.set()
        loop.call_later(PATH_CHECK_S, self._check_path)
        try:
            loop.run_forever()
        except BaseException as exc:  # noqa: BLE001 - a dead socket thread must be a trip, not silence
            if not self._closing and self.on_failure is not None:
                self.on_failure(f"control socket thread died: {exc!r}")
        finally:
            self._server.close()
            loop.run_until_complete(self._server.wait_closed())
            loop.close()
        if not self._closing and self.on_failure is not None:
            self.on_failure("control socket thread stopped")

    def _is_ours(self) -> bool:
        """Whether the socket path is still the file this server bound (not removed, not replaced)."""
        try:
            st = self.path.lstat()
        except OSError:
            return False
        return stat.S_ISSOCK(st.st_mode) and (st.st_dev, st.st_ino) == self._identity

    def _check_path(self) -> None:
        """A removed (or replaced) socket file leaves ctl, and so the operator's stop, unable to
        reach the daemon while the loop would go on driving: that is a trip."""
        if self._closing or self._path_lost:
            return
        if not self._is_ours():
            self._path_lost = True
            if self.on_failure is not None:
                self.on_failure(f"the control socket {self.path} was removed or replaced: ctl can no longer "
                                f"reach the daemon")
            return
        assert self._loop is not None
        self._loop.call_later(PATH_CHECK_S, self._check_path)

    def close(self) -> None:
        """Stop serving, close every connection, remove the socket file (only if it is still ours:
        a file put in its place is someone else's)."""
        self._closing = True
        if self._loop is not None and self._thread is not None and self._thread.is_alive():
            self._loop.call_soon_threadsafe(self._loop.stop)
            self._thread.join(5.0)
        if self._identity is not None and self._is_ours():
            self.path.unlink(missing_ok=True)

    # -- one connection -------------------------------------------------------------------
    async def _serve(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        if self.clients >= self.max_clients:
            self.refused += 1
            await self._send(writer, {"ok": False, "error": f"busy: {self.clients} clients connected "
                                                            f"(daemon.max_clients = {self.max_clients})"})
            await self._close(writer)
            return
        self.clients += 1
        peer = peer_credentials(writer.get_extra_info("socket"))
        timeout = FIRST_LINE_TIMEOUT_S
        try:
            while True:
                try:
                    line = await asyncio.wait_for(reader.readline(), timeout)
                except asyncio.TimeoutError:
                    break
                except (ValueError, asyncio.LimitOverrunError):
                    await self._send(writer, {"ok": False, "error": f"request longer than {MAX_LINE} bytes"})
                    break
                if not line:
                    break
                await self._limit.take()
                self.requests += 1
                await self._send(writer, await self._answer(line, peer))
                timeout = IDLE_TIMEOUT_S
        except (ConnectionError, OSError):
            pass
        finally:
            self.clients -= 1
            await self._close(writer)

    async def _answer(self, line: bytes, peer: dict[str, int] | None) -> dict[str, Any]:
        try:
            request = json.loads(line)
        except (ValueError, RecursionError) as exc:
            return {"ok": False, "error": f"not JSON: {str(exc)[:200]}"}
        if not isinstance(request, dict):
            return {"ok": False, "error": f"a request is a JSON object like {{\"cmd\": \"status\"}}, "
                                          f"not {type(request).__name__}"}
        try:
            return await self.handler(request, peer)
        except Exception as exc:  # noqa: BLE001 - a request must never take the socket down
            return {"ok": False, "error": f"internal error: {exc!r}"}

    @staticmethod
    async def _send(writer: asyncio.StreamWriter, reply: dict[str, Any]) -> None:
        try:
            writer.write(_reply_bytes(reply))
            await asyncio.wait_for(writer.drain(), 5.0)
        except (ConnectionError, OSError, asyncio.TimeoutError):
            pass

    @staticmethod
    async def _close(writer: asyncio.StreamWriter) -> None:
        try:
            writer.close()
            await asyncio.wait_for(writer.wait_closed(), 2.0)
        except (ConnectionError, OSError, asyncio.TimeoutError):
            pass
