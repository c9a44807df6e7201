"""``rtctl ctl``: the client of the daemon's control socket (one JSON line each way)."""

from __future__ import annotations

import json
import socket
from typing import Any


def send_command(path: str, cmd: str, arg: Any = None, timeout_s: float = 5.0, **extra: Any) -> dict[str, Any]:
    """Send one command; the daemon's reply. OSError if no daemon listens on ``path``."""
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
        s.settimeout(timeout_s)
        s.connect(path)
        s.sendall((json.dumps({"cmd": cmd, "arg": arg, **extra}) + "\n").encode())
        data = b""
        while not data.endswith(b"\n"):
            chunk = s.recv(65536)
            if not chunk:
                break
            data += chunk
    return json.loads(data or b'{"ok": false, "error": "the daemon closed the connection"}')


def parse_setpoint(text: str) -> tuple[str | None, float]:
    """``x=0.1`` -> ("x", 0.1); ``0.1`` -> (None, 0.1): the daemon checks the name is its
    plant's actuated coordinate."""
    name, sep, value = text.partition("=")
    try:
        return (name.strip() if sep else None), float(value if sep else name)
    except ValueError:
        raise ValueError(f"set point {text!r} is not NAME=<number> (e.g. x=0.1)") from None
