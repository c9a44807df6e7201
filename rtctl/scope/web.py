"""The built-in scope's web server: the page, its script, and a Server-Sent Events stream
per client (the standard library's threaded HTTP server; no framework, no network).

Routes: ``/`` the page, ``/scope.js`` and ``/scope.css`` (files of ``rtctl/scope/page``,
nothing else on disk is served), ``/stream`` the live stream, ``/status.json`` the
scope's state. Bounds: at most ``max_clients`` streams (the next one is answered 503
with the reason), at most ``max_clients + 8`` connections at once (beyond, closed at
once), every request read within 10 s, a stream's socket buffer 64 KiB; a stream
whose client takes more than
``send_timeout_s`` to accept a write (stuck) or has gone (reset, closed) is dropped, its
thread ends, and nobody else waits for it (:mod:`rtctl.scope.hub`).
"""

from __future__ import annotations

import socket
import threading
from http import HTTPStatus
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from importlib import resources
from typing import Any, Callable

from ..jsonout import strict_dumps
from .hub import Hub

PAGE_FILES = {"/": ("index.html", "text/html; charset=utf-8"),
              "/index.html": ("index.html", "text/html; charset=utf-8"),
              "/scope.js": ("scope.js", "text/javascript; charset=utf-8"),
              "/scope.css": ("scope.css", "text/css; charset=utf-8")}
EXTRA_CONNECTIONS = 8     # page loads and status requests beside the streams
REQUEST_TIMEOUT_S = 10.0  # to send a request's head
STREAM_SNDBUF = 64 * 1024  # bytes the kernel may hold for one stream (it doubles it)
HEARTBEAT_S = 2.0         # an SSE comment when there is nothing to send: a vanished client shows


def page_file(name: str) -> bytes:
    """A file of the page, from the package (shipped as package data)."""
    return (resources.files("rtctl.scope") / "page" / name).read_bytes()


class ScopeHTTPServer(ThreadingHTTPServer):
    """A thread per connection, at most ``max_connections`` of them."""

    daemon_threads = True
    allow_reuse_address = True

    def __init__(self, address: tuple[str, int], hub: Hub, status: Callable[[], dict[str, Any]],
                 send_timeout_s: float = 5.0) -> None:
        self.hub = hub
        self.status = status
        self.send_timeout_s = send_timeout_s
        self.max_connections = hub.max_clients + EXTRA_CONNECTIONS
        self._slots = threading.BoundedSemaphore(self.max_connections)
        self.connections_refused = 0
        self.page = {route: (page_file(name), kind) for route, (name, kind) in PAGE_FILES.items()}
        if ":" in address[0]:
            self.address_family = socket.AF_INET6
        super().__init__(address, ScopeRequestHandler)

    def process_request(self, request: socket.socket, client_address: Any) -> None:
        if not self._slots.acquire(blocking=False):
            self.connections_refused += 1
            self.shutdown_request(request)  # every slot taken: no thread for this one
            return
        try:
            super().process_request(request, client_address)
        except BaseException:
            self._slots.release()
            raise

    def process_request_thread(self, request: socket.socket, client_address: Any) -> None:
        try:
            super().process_request_thread(request, client_address)
        finally:
            self._slots.release()


class ScopeRequestHandler(BaseHTTPRequestHandler):
    server: ScopeHTTPServer
    timeout = REQUEST_TIMEOUT_S
    protocol_version = "HTTP/1.1"
    server_version = "rtctl-scope"

    def log_message(self, format: str, *args: Any) -> None:
        pass  # a lab PC's terminal is not a web log

    def _reply(self, status: HTTPStatus, body: bytes, kind: str, *, cache: bool = False) -> None:
        self.send_response(status)
        self.send_header("Content-Type", kind)
        self.send_header("Content-Length", str(len(body)))
        self.send_header("Cache-Control", "max-age=60" if cache else "no-store")
        self.end_headers()
        if self.command != "HEAD":
            self.wfile.write(body)

    def do_HEAD(self) -> None:
        self.do_GET()

    def do_GET(self) -> None:
        route = self.path.split("?", 1)[0]
        if route in self.server.page:
            body, kind = self.server.page[route]
            self._reply(HTTPStatus.OK, body, kind)
        elif route == "/status.json":
            body = strict_dumps({**self.server.status(), **self.server.hub.counts()}).encode()
            self._reply(HTTPStatus.OK, body, "application/json")
        elif route == "/stream":
            self._stream()
        else:
            self._reply(HTTPStatus.NOT_FOUND, f"rtctl scope: no {route} here (the page is /)\n".encode(),
                        "text/plain; charset=utf-8")

    def _stream(self) -> None:
        hub = self.server.hub
        client = hub.join()
        if client is None:
            self.close_connection = True
            self._reply(HTTPStatus.SERVICE_UNAVAILABLE,
                        (f"rtctl scope: {hub.max_clients} live streams already (--max-clients "
                         f"{hub.max_clients}); close another scope page or start the scope with a "
                         f"larger --max-clients\n").encode(), "text/plain; charset=utf-8")
            return
        self.close_connection = True
        try:
            self.connection.settimeout(self.server.send_timeout_s)
            # the kernel's share of a stuck client's backlog is bounded too
            self.connection.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, STREAM_SNDBUF)
            self.send_response(HTTPStatus.OK)
            self.send_header("Content-Type", "text/event-stream")
            self.send_header("Cache-Control", "no-store")
            self.send_header("X-Accel-Buffering", "no")
            self.end_headers()
            self.wfile.write(b"retry: 1000\n\n")
            self.wfile.flush()
            while True:
                frames = client.take(HEARTBEAT_S)
                if frames is None:
                    return  # closed: the scope stops, or this client fell a control queue behind
                self.wfile.write(b"".join(frames) if frames else b": alive\n\n")
                self.wfile.flush()
        except (OSError, ValueError):
            return  # vanished (reset, closed) or stuck (the write timed out): dropped
        finally:
            hub.leave(client)


def start_web(host: str, port: int, hub: Hub, status: Callable[[], dict[str, Any]],
              send_timeout_s: float = 5.0) -> tuple[ScopeHTTPServer, threading.Thread]:
    """The server bound on ``host:port`` (0: a free port) and its serving thread, started."""
    server = ScopeHTTPServer((host, port), hub, status, send_timeout_s)
    thread = threading.Thread(target=server.serve_forever, kwargs={"poll_interval": 0.2},
                              name="rtctl-scope-http", daemon=True)
    thread.start()
    return server, thread
