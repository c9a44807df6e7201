"""Paths the daemon is given are checked before anything starts: a socket path longer than
a Unix socket's address holds is exit 2 naming the key, not an error of the transport."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
from pathlib import Path

import pytest

from rtctl.runtime.control_socket import MAX_SOCKET_PATH_BYTES, SocketPathError, prepare_socket_path


def _path_of_length(root: Path, length: int) -> Path:
    stem = str(root / "s")
    return Path(stem + "x" * (length - len(os.fsencode(stem)) - 5) + ".sock")


def test_the_longest_socket_path_allowed_binds_and_one_byte_more_is_refused(tmp_path):
    longest = _path_of_length(tmp_path, MAX_SOCKET_PATH_BYTES)
    assert len(os.fsencode(longest)) == MAX_SOCKET_PATH_BYTES
    prepare_socket_path(longest)
    server = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    try:
        server.bind(str(longest))  # the limit is the kernel's, not a guess
    finally:
        server.close()
    too_long = _path_of_length(tmp_path / "d", MAX_SOCKET_PATH_BYTES + 1)
    with pytest.raises(SocketPathError, match=f"{MAX_SOCKET_PATH_BYTES + 1} bytes long"):
        prepare_socket_path(too_long)
    assert not too_long.parent.exists()  # refused before its directory was made


def test_an_over_long_daemon_socket_is_exit_2_naming_the_key(tmp_path):
    too_long = _path_of_length(tmp_path / "ctl", 200)
    config = tmp_path / "rig.toml"
    config.write_text(f'[transport]\ninterface = "virtual"\n[daemon]\nsocket = "{too_long}"\n'
                      f'[telemetry]\npath = "{tmp_path}/runs"\n')
    out = subprocess.run([sys.executable, "-m", "rtctl.cli", "daemon", "--config", str(config)], capture_output=True,
                         text=True, timeout=120)
    assert out.returncode == 2, out.stderr
    assert "daemon.socket:" in out.stderr and "200 bytes long" in out.stderr
    assert "Traceback" not in out.stderr and "transport" not in out.stderr.split("daemon.socket:")[1]
    assert not (tmp_path / "ctl").exists()
