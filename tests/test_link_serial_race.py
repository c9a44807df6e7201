"""A second reader of the driver's tty (an ordinary accident on a lab PC: a terminal program
left open on the adapter) takes bytes the link's select() saw. The read then finds nothing:
EAGAIN when the tty reads with VMIN > 0 (the other program may have set it: termios is the
tty's, not the descriptor's), an empty read with VMIN = 0, as pyserial leaves it. Neither is
a lost link; the other side closing is."""

from __future__ import annotations

import contextlib
import os
import select
import termios
import tty

import pytest
import serial

import firmware_protocol as fp
from rtctl.config import TransportSection
from firmware_protocol import endpoint as endpoint_module
from rtctl.runtime.link import LinkLost, SerialLink

REAL_SELECT = select.select


@pytest.fixture
def pty_link():
    master, slave = os.openpty()
    tty.setraw(master)
    tty.setraw(slave)
    name = os.ttyname(slave)
    link = SerialLink(TransportSection(kind="serial", interface="serial", device=name), 0,
                      port=serial.Serial(name, 1_000_000, timeout=0))
    thief = os.open(name, os.O_RDWR | os.O_NONBLOCK | os.O_NOCTTY)  # the second reader of the same tty
    yield link, master, thief
    link.close()
    for fd in (thief, slave, master):
        with contextlib.suppress(OSError):  # a test may have closed one already
            os.close(fd)


@pytest.mark.parametrize("vmin", [0, 1], ids=["empty-read", "EAGAIN"])
def test_bytes_taken_by_another_reader_after_select_are_not_a_lost_link(pty_link, monkeypatch, vmin):
    link, master, thief = pty_link
    attrs = termios.tcgetattr(thief)
    attrs[6][termios.VMIN] = vmin
    termios.tcsetattr(thief, termios.TCSANOW, attrs)  # the other program's setting, for the tty
    status = fp.encode_serial(fp.Status(state=fp.DriverState.IDLE, watchdog_armed=False,
                                        watchdog_action=fp.WatchdogAction.BRAKE, handshake_ok=True,
                                        faults=fp.FaultFlags.NONE, last_command_cycle=0, applied_force=0.0,
                                        stale_commands=0), 0)
    stolen: list[bytes] = []
    calls = {"n": 0}

    def select_then_the_other_reader_wins(r, w, x, timeout):
        calls["n"] += 1
        if calls["n"] == 2:
            os.write(master, status)  # the driver goes on talking
        ready = REAL_SELECT(r, w, x, timeout)
        if ready[0] and calls["n"] == 1:
            stolen.append(os.read(thief, 4096))  # the other process reads first, this once
        return ready

    monkeypatch.setattr(endpoint_module.select, "select", select_then_the_other_reader_wins)
    os.write(master, status)
    got = link.recv(1.0)
    assert stolen and stolen[0] == status  # the race happened: the first frame went to the other reader
    assert isinstance(got, fp.Status)  # the link stayed and read the next one
    assert link.stats.raced_reads == 1


def test_the_other_side_closing_is_still_a_lost_link(pty_link):
    link, master, thief = pty_link
    os.close(thief)
    os.close(master)
    with pytest.raises(LinkLost):
        link.recv(1.0)
