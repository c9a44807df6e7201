"""The shipped systemd unit agrees with the daemon: its kill signal is one the daemon stops
safely on, it offers no reload the daemon cannot do, and a memory hog dies before the loop."""

from __future__ import annotations

import signal
from pathlib import Path

from rtctl.runtime.daemon_signals import STOP_SIGNALS

UNIT = Path(__file__).resolve().parent.parent / "docs" / "systemd" / "rtctl.service"


def _service_keys() -> dict[str, str]:
    keys: dict[str, str] = {}
    section = ""
    for line in UNIT.read_text().splitlines():
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        if line.startswith("["):
            section = line
        elif section == "[Service]":
            name, _, value = line.partition("=")
            keys[name] = value
    return keys


def test_the_unit_stops_with_a_safe_stop_signal_offers_no_reload_and_shields_the_loop_from_oom():
    keys = _service_keys()
    assert signal.Signals[keys["KillSignal"]] in STOP_SIGNALS
    assert "ExecReload" not in keys  # systemctl reload is refused rather than killing the daemon
    assert -1000 < int(keys["OOMScoreAdjust"]) < 0  # killable if it leaks, but after any ordinary process
    assert keys["Type"] == "notify" and keys["Restart"] == "on-failure"


def test_the_unit_gives_the_daemon_the_cache_rtctl_build_fills_inside_its_state_directory():
    keys = _service_keys()
    name, _, cache = keys["Environment"].partition("=")
    assert name == "RTCTL_CACHE_DIR"
    assert cache.startswith(f"/var/lib/{keys['StateDirectory']}/")  # the user's, writable, kept across restarts
    assert f"RTCTL_CACHE_DIR={cache} " in UNIT.read_text() and "rtctl build --config" in UNIT.read_text()
