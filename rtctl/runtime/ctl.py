"""``rtctl ctl``: the client of the daemon's control socket (one JSON line each way).

Cheap to start on purpose (``watch -n0.2 rtctl ctl status``): the standard library and
:mod:`rtctl.jsonout` only. The socket's path is read from the rig's TOML with ``tomllib``
alone (:func:`socket_from_config`, :mod:`rtctl.rig_toml`), not through :mod:`rtctl.config`,
whose validation imports pydantic, the codecs and python-can: many times what the socket's
answer costs.
"""

from __future__ import annotations

import json
import math
import socket
from pathlib import Path
from typing import Any

from ..jsonout import strict_dumps
from ..rig_toml import RigTomlError, read_rig_toml, resolve_rig_path, rig_table

# rtctl.config.DaemonSection's default socket, restated so that ctl does not import the
# validated configuration (a test keeps the two equal).
DEFAULT_SOCKET = "/run/rtctl/rtctl.sock"


CtlConfigError = RigTomlError  # what ctl raises for a config it cannot read


def socket_from_config(path: str | Path) -> str:
    """``daemon.socket`` of the rig configuration at ``path``, resolved as
    :func:`rtctl.config.load_config` resolves it; :data:`DEFAULT_SOCKET` when the key is
    absent. Only this key is read and checked; the daemon validates the rest when it starts."""
    text = rig_table(read_rig_toml(path), "daemon", path).get("socket", DEFAULT_SOCKET)
    if not isinstance(text, str):
        raise CtlConfigError(f"{path}: daemon.socket must be a string (a path), not {type(text).__name__}")
    if not text:
        raise CtlConfigError(f"{path}: daemon.socket is empty: name the daemon's socket")
    return str(resolve_rig_path(text, path))


def send_command(path: str, cmd: str, arg: Any = None, timeout_s: float = 5.0, **extra: Any) -> dict[str, Any]:
    """Send one command; the daemon's reply. OSError if no daemon listens on ``path``,
    ValueError if the reply is not JSON."""
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
        s.settimeout(timeout_s)
        s.connect(path)
        s.sendall((strict_dumps({"cmd": cmd, "arg": arg, **extra}) + "\n").encode())
        data = b""
        while not data.endswith(b"\n"):
            chunk = s.recv(65536)
            if not chunk:
                break
            data += chunk
    return json.loads(data or b'{"ok": false, "error": "the daemon closed the connection"}')


def parse_setpoint(text: str) -> tuple[str | None, float]:
    """``x=0.1`` -> ("x", 0.1); ``0.1`` -> (None, 0.1): the daemon checks the name is its
    plant's actuated coordinate. A value that is not a finite number is refused."""
    name, sep, value = text.partition("=")
    try:
        number = float(value if sep else name)
    except ValueError:
        raise ValueError(f"set point {text!r} is not NAME=<number> (e.g. x=0.1)") from None
    if not math.isfinite(number):
        raise ValueError(f"set point {text!r} is not a finite number")
    return (name.strip() if sep else None), number


def encoder_line(status: dict[str, Any]) -> str:
    """One line of the encoder check: each coordinate in SI (angles also in degrees),
    the raw counts of the last SENSOR, the driver's state."""
    parts = []
    for name, entry in (status.get("state") or {}).items():
        unit = entry.get("unit", "")
        if unit.endswith("/s"):
            continue
        value = entry.get("value")
        if value is None:
            parts.append(f"{name} = ?")
        elif unit == "rad":
            parts.append(f"{name} = {value:+.4f} rad ({math.degrees(value):+7.2f} deg)")
        else:
            parts.append(f"{name} = {value:+.4f} {unit}")
    counts = status.get("counts") or {}
    if counts:
        parts.append(f"counts cart {counts.get('cart')} pend {counts.get('pend')}")
    driver = (status.get("driver") or {}).get("state")
    parts.append(f"driver {driver}  cycle {status.get('cycle')}  mode {status.get('mode')}")
    return "   ".join(parts)


def watch_encoders(path: str, seconds: float | None, say: Any, period_s: float = 0.2) -> int:
    """``rtctl ctl encoders``: the encoder check (the loop cycles with the driver IDLE),
    one line every ``period_s`` until ``seconds`` or Ctrl-C, then ``stop``. Returns the
    exit status: 0, or 1 when the daemon refused or tripped."""
    import time

    reply = send_command(path, "encoders")
    if not reply.get("ok"):
        say(f"rtctl: refused: {reply.get('error', 'no reason given')}")
        return 1
    say(f"encoder check: {reply.get('did', '')}; push the cart and tilt the pendulum by hand (Ctrl-C ends it)")
    end = None if seconds is None else time.monotonic() + seconds
    code = 0
    try:
        while end is None or time.monotonic() < end:
            status = send_command(path, "status")
            say(encoder_line(status))
            if status.get("mode") != "CHECKING":
                fault = status.get("fault") or {}
                say(f"the check ended: the loop is {status.get('mode')}"
                    + (f" ({fault.get('reason')})" if fault else ""))
                return 1
            time.sleep(period_s)
    except KeyboardInterrupt:
        pass
    finally:
        stopped = send_command(path, "stop")
        if not stopped.get("ok"):
            code = 1
    return code
