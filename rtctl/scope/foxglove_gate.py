"""The door in front of the Foxglove SDK's WebSocket server: at most ``max_clients``
connections, and both names of the protocol.

The SDK's server (:mod:`foxglove`) listens on a loopback port of its own; it has no
bound on its clients. This gate listens on the public ``--foxglove-port`` and relays
each connection to it byte for byte, after two things:

- past ``max_clients`` connections a new one is answered ``503 Service Unavailable``
  with the reason, and closed;
- the WebSocket subprotocol: the SDK (0.30) accepts only ``foxglove.sdk.v1``, the
  protocol's new name; clients of the older name ``foxglove.websocket.v1`` (the same
  protocol: PlotJuggler's Foxglove bridge client, older Foxglove and Lichtblick) are
  relayed as ``foxglove.sdk.v1`` and answered with the name they asked for.

A client that stops reading holds only its own relay (one 64 KiB read at a time): the
SDK's queue for it fills and drops its oldest messages (``message_backlog_size``); a
client that has accepted nothing for ``stall_s`` is disconnected. One asyncio thread
serves every connection.
"""

from __future__ import annotations

import asyncio
import re
import threading
from typing import Any

SDK_SUBPROTOCOL = "foxglove.sdk.v1"
OLD_SUBPROTOCOL = "foxglove.websocket.v1"
HEAD_LIMIT = 16 * 1024   # an HTTP request head longer than this is refused
HEAD_TIMEOUT_S = 10.0
CHUNK = 64 * 1024

_PROTOCOL_HEADER = re.compile(rb"^(sec-websocket-protocol:[ \t]*)(.*?)\r$", re.IGNORECASE | re.MULTILINE)


def _rewrite_request(head: bytes) -> tuple[bytes, bool]:
    """The request head as the SDK takes it; True when the client named the old protocol only."""
    match = _PROTOCOL_HEADER.search(head)
    if match is None:
        return head, False
    offered = [p.strip() for p in match.group(2).decode("latin-1").split(",")]
    if SDK_SUBPROTOCOL in offered or OLD_SUBPROTOCOL not in offered:
        return head, False
    return head[:match.start(2)] + SDK_SUBPROTOCOL.encode() + head[match.end(2):], True


def _rewrite_response(head: bytes) -> bytes:
    match = _PROTOCOL_HEADER.search(head)
    if match is None or match.group(2).strip() != SDK_SUBPROTOCOL.encode():
        return head
    return head[:match.start(2)] + OLD_SUBPROTOCOL.encode() + head[match.end(2):]


def _refusal(reason: str) -> bytes:
    body = (reason + "\n").encode()
    return (b"HTTP/1.1 503 Service Unavailable\r\nContent-Type: text/plain; charset=utf-8\r\n"
            b"Content-Length: " + str(len(body)).encode() + b"\r\nConnection: close\r\n\r\n" + body)


class FoxgloveGate:
    """Relays ``host:port`` to the SDK's server at ``127.0.0.1:upstream_port``; :meth:`start`
    binds (``port`` 0: a free one, then :attr:`port`) and serves in a thread of its own."""

    def __init__(self, host: str, port: int, upstream_port: int, max_clients: int, stall_s: float = 10.0) -> None:
        if max_clients < 1:
            raise ValueError(f"max_clients must be at least 1, got {max_clients}")
        self.host, self.port, self.upstream_port = host, port, upstream_port
        self.max_clients, self.stall_s = max_clients, stall_s
        self.active = 0
        self.refused = 0
        self.served = 0
        self.dropped_stalled = 0
        self._loop = asyncio.new_event_loop()
        self._server: asyncio.base_events.Server | None = None
        self._thread = threading.Thread(target=self._loop.run_forever, name="rtctl-scope-foxglove-gate", daemon=True)

    def start(self) -> None:
        self._server = self._loop.run_until_complete(
            asyncio.start_server(self._serve, self.host, self.port, limit=HEAD_LIMIT))
        self.port = self._server.sockets[0].getsockname()[1]
        self._thread.start()

    def stop(self) -> None:
        if not self._thread.is_alive():
            return

        async def close() -> None:
            assert self._server is not None
            self._server.close()
            for task in asyncio.all_tasks():
                if task is not asyncio.current_task():
                    task.cancel()

        asyncio.run_coroutine_threadsafe(close(), self._loop).result(timeout=5)
        self._loop.call_soon_threadsafe(self._loop.stop)
        self._thread.join(timeout=5)

    def counts(self) -> dict[str, Any]:
        return {"clients": self.active, "max_clients": self.max_clients, "served": self.served,
                "refused": self.refused, "dropped_stalled": self.dropped_stalled}

    async def _serve(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        if self.active >= self.max_clients:
            self.refused += 1
            await self._refuse(reader, writer)
            return
        self.active += 1
        self.served += 1
        upstream_writer = None
        try:
            head = await asyncio.wait_for(reader.readuntil(b"\r\n\r\n"), HEAD_TIMEOUT_S)
            head, alias = _rewrite_request(head)
            up_reader, upstream_writer = await asyncio.open_connection("127.0.0.1", self.upstream_port,
                                                                       limit=HEAD_LIMIT)
            upstream_writer.write(head)
            answer = await asyncio.wait_for(up_reader.readuntil(b"\r\n\r\n"), HEAD_TIMEOUT_S)
            writer.write(_rewrite_response(answer) if alias else answer)
            await asyncio.gather(self._pump(reader, upstream_writer), self._pump(up_reader, writer))
        except (OSError, asyncio.IncompleteReadError, asyncio.LimitOverrunError, asyncio.TimeoutError,
                ValueError):
            pass  # a client gone, a head too long or too slow: the connection closes
        finally:
            self.active -= 1
            for w in (writer, upstream_writer):
                if w is not None:
                    w.close()

    async def _pump(self, source: asyncio.StreamReader, sink: asyncio.StreamWriter) -> None:
        """Copy until either side closes; a sink that accepts nothing for ``stall_s`` ends it."""
        try:
            while data := await source.read(CHUNK):
                sink.write(data)
                try:
                    await asyncio.wait_for(sink.drain(), self.stall_s)
                except asyncio.TimeoutError:
                    self.dropped_stalled += 1
                    raise
        finally:
            sink.close()  # the other direction ends with it

    async def _refuse(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        try:
            await asyncio.wait_for(reader.readuntil(b"\r\n\r\n"), 2.0)
        except (OSError, asyncio.IncompleteReadError, asyncio.LimitOverrunError, asyncio.TimeoutError):
            pass
        try:
            writer.write(_refusal(f"rtctl scope: {self.max_clients} Foxglove clients already (--max-clients "
                                  f"{self.max_clients}); close another or start the scope with a larger "
                                  f"--max-clients"))
            await asyncio.wait_for(writer.drain(), 2.0)
        except (OSError, asyncio.TimeoutError):
            pass
        finally:
            writer.close()
