"""The control loop's modes (their integer values also cross into compiled code), and
which operator command is allowed in which mode.

The mode table is the one place that says what a command may do: every command from
the control socket (and ``--autostart``) is checked against it by the loop's own
thread, just before it is carried out, so no order of commands can leave the motor
driven without the loop's checks (``arm`` while RUNNING used to zero the force of a
balancing pendulum with the driver still enabled).
"""

from __future__ import annotations

import enum


class Mode(enum.IntEnum):
    """IDLE (no traffic) -> ARMED (cycling, force 0) -> CATCHING (waiting for the
    pendulum to enter the catch window) -> RUNNING (the law balances) -> STOPPED; any
    check that trips -> FAULT. CHECKING: the encoder check, cycling with the driver
    IDLE (no ENABLE, no COMMAND), from IDLE or STOPPED. SWINGING: from ARMED with the
    pendulum hanging, the swing-up (the tracked minimum-time plan, or the energy law)
    swings it up and hands over to the law (RUNNING) inside its window; a catch that
    fails swings again on the energy law, a bounded number of times.

    The rules while SWINGING (the compiled decision's checks, every cycle): the force
    within the clamp and the cart within the travel soft limit, as in every mode; the
    angle window does not apply (the pendulum goes round), replaced by a bound on the
    pendulum's rate (the swing overshooting its energy) and on its angle (a turn and a
    half from upright: it must not spin); a time budget from the command to the catch
    (``swingup.budget_s``); the driver must stay ENABLED."""

    IDLE = 0
    ARMED = 1
    CATCHING = 2
    RUNNING = 3
    STOPPED = 4
    FAULT = 5
    CHECKING = 6
    SWINGING = 7


class CommandRefused(RuntimeError):
    """An operator command the mode table does not allow now; the message names the mode."""


_ALL = frozenset(Mode)

# command -> (the modes it is allowed in, what it does to the driver and the loop)
COMMANDS: dict[str, tuple[frozenset[Mode], str]] = {
    "status": (_ALL, "nothing: reports the loop, the driver and the counters"),
    "arm": (frozenset({Mode.IDLE, Mode.STOPPED, Mode.CHECKING}),
            "driver ENABLED, force 0; the loop cycles and checks the cart (ARMED)"),
    "start": (frozenset({Mode.ARMED}), "waits for the catch window, then the law balances (CATCHING)"),
    "swingup": (frozenset({Mode.ARMED}),
                "with the pendulum hanging: the swing-up law swings it up and the law catches it "
                "(SWINGING, then RUNNING); needs [swingup] gains in the rig config"),
    "stop": (_ALL, "force 0, driver disabled (STOPPED; a FAULT stays latched)"),
    "estop": (_ALL, "ESTOP to the driver, force 0, latched FAULT"),
    "encoders": (frozenset({Mode.IDLE, Mode.STOPPED}),
                 "the encoder check: the loop cycles with the driver IDLE (never ENABLE, never a COMMAND) "
                 "so x and theta can be checked by hand (CHECKING; stop ends it)"),
    "reset": (frozenset({Mode.FAULT}), "clears the latched fault, here and in the driver if its cause is gone (IDLE)"),
    "setpoint": (_ALL, "a new cart set point inside the soft limits (acts while RUNNING, rate-limited)"),
    "trajectory": (_ALL, "a new cart reference from a trajectory file (acts while RUNNING, rate-limited)"),
}


def allowed_modes(command: str) -> frozenset[Mode]:
    """The modes ``command`` is allowed in; KeyError for an unknown command."""
    return COMMANDS[command][0]


def check_command(command: str, mode: Mode, fault_reason: str | None = None) -> None:
    """Raise :class:`CommandRefused`, naming the mode and what would be allowed, unless
    the table allows ``command`` in ``mode``."""
    if command not in COMMANDS:
        raise CommandRefused(f"unknown command {command!r}; commands: {', '.join(COMMANDS)}")
    modes = allowed_modes(command)
    if mode in modes:
        return
    if mode == Mode.FAULT:
        raise CommandRefused(f"{command} refused: the loop is in FAULT ({fault_reason or 'latched'}); "
                             f"reset the fault first")
    where = ", ".join(m.name for m in Mode if m in modes)
    advice = " (stop first)" if mode in (Mode.ARMED, Mode.CATCHING, Mode.RUNNING, Mode.SWINGING) else ""
    raise CommandRefused(f"{command} refused: the loop is {mode.name}; {command} is allowed in {where}{advice}")
