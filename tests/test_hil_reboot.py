"""The HIL driver reports its encoders and can reboot (faults.driver_reboot_at_s).

Driven on the rig's simulated clock (whole internal steps), as tests/test_hil_rig.py does,
so every time here is exact.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from firmware_protocol import (
    Command,
    Control,
    ControlRequest,
    DriverState,
    EncoderReport,
    EStop,
    FaultFlags,
    Hello,
    LimitsConfig,
    Sensor,
    SetLimits,
    SetWatchdog,
    Status,
    Sync,
    VersionReport,
    WatchdogAction,
    WatchdogConfig,
    encoder_report,
    host_hello,
)
from firmware_protocol.dbc import PROTOCOL_VERSION
from hil import stepper as st
from hil.config import ConfigError, config_from_mapping, describe_keys
from hil.rig import Rig

STEPS_PER_MS = 10  # 10 kHz internal
CART, PEND = 32594.9, 4096
SCALES = {"cart_counts_per_m": CART, "pend_counts_per_rev": PEND}


def make_rig(**sections) -> Rig:
    document = {"driver": {"lag_ms": 0.0}, "encoders": dict(SCALES)}
    for name, table in sections.items():
        document.setdefault(name, {}).update(table)
    rig = Rig(config_from_mapping(document))
    rig.boot()
    rig.drain()
    return rig


def handle(rig: Rig, msg) -> list:
    rig.handle(msg)
    return rig.drain()


def only(messages: list, kind: type):
    found = [m for m in messages if isinstance(m, kind)]
    assert len(found) == 1, messages
    return found[0]


def cycle(rig: Rig, k: int, force: float | None = None) -> tuple[list, Sensor]:
    """1 ms of plant time (what the rig sent meanwhile), then SYNC(k) -> SENSOR [-> COMMAND]."""
    rig.advance_to(rig.step + STEPS_PER_MS)
    meanwhile = rig.drain()
    sensor = only(handle(rig, Sync(k)), Sensor)
    if force is not None:
        rig.handle(Command(k, force))
    return meanwhile, sensor


def test_every_version_report_is_followed_by_the_configured_encoder_report():
    rig = Rig(config_from_mapping({"encoders": SCALES}))
    rig.boot()
    boot = rig.drain()
    assert [type(m) for m in boot[:2]] == [VersionReport, EncoderReport]
    assert boot[1] == encoder_report(CART, PEND) == EncoderReport(32594.9, 4096)
    version, encoders = handle(rig, host_hello())
    assert isinstance(version, VersionReport) and encoders == EncoderReport(32594.9, 4096)
    mismatch = handle(rig, Hello(PROTOCOL_VERSION[0] + 1, 0))  # a HELLO the driver refuses is answered too
    kinds = [type(m) for m in mismatch]
    assert kinds[kinds.index(VersionReport) + 1] is EncoderReport


REBOOT_S = 0.0555  # between the 100 ms heartbeats, so the announcements come alone


def test_a_reboot_is_a_power_up_announced_again_and_enable_waits_for_a_hello():
    # A hand holds the plant still (no force is ever commanded), so the counts say what the reboot did.
    rig = make_rig(rig={"initial": {"x": 0.05, "theta": 0.1}, "hold": "until_driven"},
                   faults={"driver_reboot_at_s": [REBOOT_S]})
    handle(rig, host_hello())
    assert only(handle(rig, SetWatchdog(50_000, WatchdogAction.COAST)), WatchdogConfig).timeout_us == 50_000
    assert only(handle(rig, SetLimits(5.0, -20_000, 20_000)), LimitsConfig).force_limit == 5.0
    assert only(handle(rig, Control(ControlRequest.ENABLE)), Status).state is DriverState.ENABLED
    before = (round(0.05 * CART), round(0.1 * PEND / (2 * math.pi)))
    k, reboot = 0, []
    while not reboot:
        meanwhile, sensor = cycle(rig, k, 0.0)
        rig.handle(Command(k + 7, 0.0))  # a stale COMMAND: STATUS counts it
        if any(isinstance(m, VersionReport) for m in meanwhile):
            reboot = meanwhile
        else:
            assert (sensor.cart_counts, sensor.pend_counts) == before and sensor.state is DriverState.ENABLED
        k += 1
    assert reboot == [
        VersionReport(*PROTOCOL_VERSION, 1, 0, 0),
        EncoderReport(32594.9, 4096),
        WatchdogConfig(20_000, WatchdogAction.BRAKE),  # the boot config, not the host's 50 ms
        LimitsConfig(16.5, -32768, 32767),  # the boot limits, not the host's window
        Status(state=DriverState.IDLE, watchdog_armed=False, watchdog_action=WatchdogAction.BRAKE,
               handshake_ok=False, faults=FaultFlags.NONE, last_command_cycle=0, applied_force=0.0,
               stale_commands=0),
    ]
    assert (sensor.cart_counts, sensor.pend_counts) == (0, 0)  # both counters restarted at the present pose
    assert sensor.state is DriverState.IDLE and not sensor.watchdog_armed
    assert rig.firmware.motor_mode == st.COAST and rig.firmware.applied_force == 0.0
    # The handshake is lost: ENABLE is ignored (and says so) until a HELLO.
    refused = only(handle(rig, Control(ControlRequest.ENABLE)), Status)
    assert refused.state is DriverState.IDLE and not refused.handshake_ok
    ignored = rig.firmware.counters["ignored_commands"]
    rig.handle(Command(k - 1, 3.0))
    assert rig.firmware.counters["ignored_commands"] == ignored + 1 and rig.firmware.applied_force == 0.0
    assert [type(m) for m in handle(rig, host_hello())] == [VersionReport, EncoderReport]
    assert only(handle(rig, Control(ControlRequest.ENABLE)), Status).state is DriverState.ENABLED
    truth = rig.truth_arrays()
    reboot_t = math.ceil(REBOOT_S * 1e4) / 1e4
    assert list(truth["transition_reason"]).count("reboot") == 1
    index = list(truth["transition_reason"]).index("reboot")
    assert truth["transition_t"][index] == pytest.approx(reboot_t, abs=1e-12)
    assert truth["transition_state"][index] == DriverState.IDLE and truth["transition_faults"][index] == 0
    after = truth["sync_t"] > reboot_t
    assert not np.any(truth["sync_cart_counts"][after]) and not np.any(truth["sync_pend_counts"][after])
    assert rig.summary()["firmware"]["reboots"] == 1


def test_a_reboot_while_driving_coasts_the_motor_and_counts_from_zero_where_it_was():
    reboot_s = 0.0305
    rig = make_rig(rig={"initial": {"theta": 0.0}}, output={"record_steps": True},
                   faults={"driver_reboot_at_s": [reboot_s]})
    handle(rig, host_hello())
    handle(rig, Control(ControlRequest.ENABLE))
    for k in range(80):  # the host goes on commanding 2 N: the rebooted driver ignores it
        cycle(rig, k, 2.0)
    truth = rig.truth_arrays()
    step_t, mode, force = truth["step_t"], truth["step_mode"], truth["step_motor_force"]
    reboot_t = math.ceil(reboot_s * 1e4) / 1e4
    driven = (step_t > 0.002) & (step_t <= reboot_t + 1e-9)
    assert set(mode[driven]) == {st.DRIVE} and np.all(force[driven] == 2.0)
    assert set(mode[step_t > reboot_t + 1e-9]) == {st.COAST} and not np.any(force[step_t > reboot_t + 1e-9])
    assert rig.firmware.faults == FaultFlags.NONE  # IDLE: no watchdog runs, nothing latches
    # The accumulators restart at 0 at the pose of the reboot (the count rule with that zero).
    x_reboot = truth["step_x"][np.argmin(abs(step_t - reboot_t))]
    after = truth["sync_t"] > reboot_t
    zero = (math.floor(x_reboot[0] * CART + 0.5), math.floor(x_reboot[1] * PEND / (2 * math.pi) + 0.5))
    x = truth["sync_x"][after]
    np.testing.assert_array_equal(truth["sync_cart_counts"][after], np.floor(x[:, 0] * CART + 0.5) - zero[0])
    np.testing.assert_array_equal(truth["sync_pend_counts"][after],
                                  np.floor(x[:, 1] * PEND / (2 * math.pi) + 0.5) - zero[1])
    assert abs(x_reboot[0]) * CART > 10  # the cart had moved: the restart is visible


def test_a_fault_whose_cause_lasts_is_seen_again_at_once_and_an_event_fault_is_forgotten():
    rig = make_rig(faults={"driver_reboot_at_s": [0.0505, 0.2505],
                           "driver_fault": [{"at_s": 0.01, "fault": "ESTOP_INPUT", "duration_s": 0.1}]})
    handle(rig, host_hello())
    k, announced = 0, []
    while rig.t < 0.26:
        meanwhile, _ = cycle(rig, k)
        if any(isinstance(m, VersionReport) for m in meanwhile):
            announced.append(only(meanwhile, Status))
        k += 1
        if k == 150:  # the e-stop input was released at 0.11 s: reset, then an ESTOP frame (an event)
            assert only(handle(rig, Control(ControlRequest.RESET_FAULT)), Status).state is DriverState.IDLE
            assert only(handle(rig, EStop()), Status).faults == FaultFlags.ESTOP_COMMAND
    assert [(s.state, s.faults) for s in announced] == [
        (DriverState.FAULT, FaultFlags.ESTOP_INPUT),  # the input still held at the first reboot
        (DriverState.IDLE, FaultFlags.NONE),  # the e-stop frame was an event: gone with the reboot
    ]
    reboots = [(tr.state, tr.faults) for tr in rig.firmware.transitions if tr.reason == "reboot"]
    assert reboots == [(s.state, s.faults) for s in announced]
    assert rig.summary()["firmware"]["reboots"] == 2


def test_reboot_times_are_validated_naming_the_key():
    assert config_from_mapping({}).faults.driver_reboot_at_s == ()
    assert config_from_mapping({"faults": {"driver_reboot_at_s": [12, 30.5]}}).faults.driver_reboot_at_s == (12.0, 30.5)
    for value, words in (([1.0, -2.0], ["faults.driver_reboot_at_s[1]", "greater than or equal to 0", "-2.0"]),
                         ([1e8], ["faults.driver_reboot_at_s[0]", "less than or equal to"]),
                         (["12"], ["faults.driver_reboot_at_s[0]", "number", "'12'"]),
                         ([True], ["faults.driver_reboot_at_s[0]", "number"]),
                         (12.0, ["faults.driver_reboot_at_s", "12.0"])):
        with pytest.raises(ConfigError) as err:
            config_from_mapping({"faults": {"driver_reboot_at_s": value}})
        assert all(word in str(err.value) for word in words), str(err.value)
    assert "driver_reboot_at_s" in describe_keys()
