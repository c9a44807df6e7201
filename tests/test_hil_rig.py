"""The HIL rig without a bus: firmware state machine, watchdog, limits, encoders, power stage, scenario.

Every test drives :class:`hil.rig.Rig` on its simulated clock (whole internal
steps), so the timing assertions here are exact, not wall-clock figures.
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
    Power,
    Sensor,
    SetLimits,
    SetWatchdog,
    Status,
    Sync,
    VersionReport,
    WatchdogAction,
    WatchdogConfig,
    host_hello,
)
from firmware_protocol.dbc import PROTOCOL_VERSION
from firmware_protocol.driver_rules import ARM_TIMEOUT_US
from hil import stepper as st
from hil.config import config_from_mapping
from hil.rig import Rig

STEPS_PER_MS = 10  # 10 kHz internal


def make_rig(**sections) -> Rig:
    document = {"rig": {"initial": {"theta": 0.0}}, "driver": {"lag_ms": 0.0}}
    for name, table in sections.items():
        if isinstance(table, dict):
            document.setdefault(name, {}).update(table)
        else:
            document[name] = table
    rig = Rig(config_from_mapping(document))
    rig.boot()
    rig.drain()  # the boot announcements (checked on their own below)
    return rig


def replies(rig: Rig, msg) -> list:
    rig.handle(msg)
    return rig.drain()


def only(messages: list, kind: type):
    found = [m for m in messages if isinstance(m, kind)]
    assert len(found) == 1, messages
    return found[0]


def enable(rig: Rig) -> Status:
    replies(rig, host_hello())
    return only(replies(rig, Control(ControlRequest.ENABLE)), Status)


def cycle(rig: Rig, k: int, force: float | None = None, ms: int = 1) -> Sensor:
    """One 1 kHz control cycle: the plant runs 1 ms, SYNC, then (optionally) COMMAND."""
    rig.advance_to(rig.step + ms * STEPS_PER_MS)
    sensor = only(replies(rig, Sync(k % 65536)), Sensor)
    if force is not None:
        rig.handle(Command(k % 65536, force))
    return sensor


# -- boot, handshake, enable ---------------------------------------------------------------

def test_boot_announces_version_encoders_watchdog_limits_and_status():
    rig = Rig(config_from_mapping({}))
    rig.boot()
    version, encoders, watchdog, limits, status = rig.drain()
    assert isinstance(version, VersionReport) and (version.protocol_major, version.protocol_minor) == PROTOCOL_VERSION
    assert encoders == EncoderReport(51200.0, 2048)  # the config's defaults
    assert watchdog == WatchdogConfig(20_000, WatchdogAction.BRAKE)  # the HIL issue's 20 ms default
    assert limits == LimitsConfig(16.5, -32768, 32767)
    assert status.state is DriverState.IDLE and not status.handshake_ok and status.faults == FaultFlags.NONE


def test_enable_is_refused_until_a_matching_hello():
    rig = make_rig()
    rig.drain()
    refused = only(replies(rig, Control(ControlRequest.ENABLE)), Status)
    assert refused.state is DriverState.IDLE and not refused.handshake_ok
    assert only(replies(rig, host_hello()), VersionReport).protocol_major == PROTOCOL_VERSION[0]
    accepted = only(replies(rig, Control(ControlRequest.ENABLE)), Status)
    assert accepted.state is DriverState.ENABLED and accepted.handshake_ok and not accepted.watchdog_armed


def test_hello_with_another_major_latches_version_mismatch_until_a_good_hello_and_reset():
    rig = make_rig()
    rig.drain()
    out = replies(rig, Hello(PROTOCOL_VERSION[0] + 1, 0))
    assert only(out, Status).faults == FaultFlags.VERSION_MISMATCH and only(out, VersionReport)
    assert only(replies(rig, Control(ControlRequest.RESET_FAULT)), Status).state is DriverState.FAULT
    replies(rig, host_hello())
    assert only(replies(rig, Control(ControlRequest.RESET_FAULT)), Status).state is DriverState.IDLE


# -- watchdog --------------------------------------------------------------------------

def test_watchdog_switches_the_motor_off_within_its_timeout_plus_one_step_and_latches():
    rig = make_rig(output={"record_steps": True})
    enable(rig)
    for k in range(50):
        cycle(rig, k, 1.0)
    last_fresh_t = rig.firmware.last_fresh_at
    for k in range(50, 80):  # SYNC only: the host went silent
        sensor = cycle(rig, k)
    assert sensor.state is DriverState.FAULT and not sensor.watchdog_armed
    arrays = rig.truth_arrays()
    step_t, mode = arrays["step_t"], arrays["step_mode"]
    first_off = step_t[np.argmax((mode != st.DRIVE) & (step_t > last_fresh_t))]
    timeout = 20e-3
    assert timeout - 1e-9 <= first_off - last_fresh_t <= timeout + rig.h + 1e-9
    assert set(mode[step_t > first_off]) == {st.BRAKE}  # boot stop action
    assert rig.firmware.faults == FaultFlags.WATCHDOG
    assert arrays["transition_faults"][-1] == FaultFlags.WATCHDOG


def test_only_reset_fault_clears_the_watchdog_fault_and_enable_must_follow():
    rig = make_rig()
    enable(rig)
    cycle(rig, 0, 0.5)
    rig.advance_to(rig.step + 30 * STEPS_PER_MS)
    assert rig.firmware.state is DriverState.FAULT
    # Nothing but RESET_FAULT clears it: commands, SYNCs, ENABLE, HELLO, DISABLE, SET_WATCHDOG.
    for msg in (Command(0, 1.0), Sync(1), Control(ControlRequest.ENABLE), host_hello(),
                Control(ControlRequest.DISABLE), SetWatchdog(5000, WatchdogAction.COAST),
                Control(ControlRequest.REQUEST_STATUS)):
        replies(rig, msg)
        assert rig.firmware.state is DriverState.FAULT and rig.firmware.faults == FaultFlags.WATCHDOG
    reset = only(replies(rig, Control(ControlRequest.RESET_FAULT)), Status)
    assert reset.state is DriverState.IDLE and reset.faults == FaultFlags.NONE  # never straight to ENABLED
    again = only(replies(rig, Control(ControlRequest.ENABLE)), Status)
    assert again.state is DriverState.ENABLED and not again.watchdog_armed


def test_an_enabled_driver_that_is_never_armed_latches_watchdog_after_the_arm_timeout():
    rig = make_rig()
    enable(rig)
    enabled_at = rig.t
    rig.advance_to(rig.step + int(ARM_TIMEOUT_US / 1e6 / rig.h) - 1)
    assert rig.firmware.state is DriverState.ENABLED
    rig.advance_to(rig.step + 2)
    assert rig.firmware.state is DriverState.FAULT and rig.firmware.faults == FaultFlags.WATCHDOG
    assert rig.firmware.transitions[-1].t == pytest.approx(enabled_at + ARM_TIMEOUT_US / 1e6)


def test_stale_commands_are_counted_and_do_not_rearm_the_watchdog():
    rig = make_rig()
    enable(rig)
    cycle(rig, 0, 1.0)
    rig.handle(Command(0, 2.0))  # duplicate for cycle 0
    rig.handle(Command(7, 2.0))  # wrong cycle
    assert rig.firmware.setpoint == 1.0 and rig.firmware.stale_commands == 2
    for k in range(1, 25):  # only stale COMMANDs (answering an old cycle) from now on
        cycle(rig, k)
        rig.handle(Command(0, 1.0))
    assert rig.firmware.state is DriverState.FAULT and rig.firmware.faults == FaultFlags.WATCHDOG


def test_sensor_flags_a_missed_command_only_while_armed():
    rig = make_rig()
    enable(rig)
    assert not cycle(rig, 0).command_missed  # not armed yet
    cycle(rig, 1, 0.0)  # arms
    assert not cycle(rig, 2, 0.0).command_missed
    assert cycle(rig, 4, 0.0).command_missed is False  # COMMAND 2 did arrive
    assert cycle(rig, 5).command_missed is False  # COMMAND 4 arrived
    assert cycle(rig, 6).command_missed is True  # COMMAND 5 never came


def test_set_watchdog_is_accepted_in_idle_only():
    rig = make_rig()
    assert only(replies(rig, SetWatchdog(3000, WatchdogAction.COAST)), WatchdogConfig) == \
        WatchdogConfig(3000, WatchdogAction.COAST)
    enable(rig)
    assert only(replies(rig, SetWatchdog(9000, WatchdogAction.BRAKE)), WatchdogConfig) == \
        WatchdogConfig(3000, WatchdogAction.COAST)
    cycle(rig, 0, 0.0)
    rig.advance_to(rig.step + 4 * STEPS_PER_MS)
    assert rig.firmware.faults == FaultFlags.WATCHDOG and rig.firmware.motor_mode == st.COAST


# -- limits --------------------------------------------------------------------------------

def test_set_limits_in_idle_clamps_the_applied_force():
    rig = make_rig()
    assert only(replies(rig, SetLimits(6.0, -25600, 25600)), LimitsConfig) == LimitsConfig(6.0, -25600, 25600)
    enable(rig)
    cycle(rig, 0, 9.0)
    status = only(replies(rig, Control(ControlRequest.REQUEST_STATUS)), Status)
    assert status.applied_force == 6.0
    cycle(rig, 1, -16.5)
    assert rig.firmware.applied_force == -6.0
    rig.advance_to(rig.step + 1)
    assert rig.stepper.drive[st.MOTOR] == -6.0  # no lag configured: the motor follows at the next step


@pytest.mark.parametrize("request_, state_setup", [
    (SetLimits(6.0, 100, 100), "idle"),      # empty window
    (SetLimits(6.0, 100, -100), "idle"),
    (SetLimits(1.0, -10, 10), "enabled"),
])
def test_set_limits_rejections_reply_the_unchanged_limits(request_, state_setup):
    rig = make_rig()
    if state_setup == "enabled":
        enable(rig)
    assert only(replies(rig, request_), LimitsConfig) == LimitsConfig(16.5, -32768, 32767)
    assert rig.firmware.counters["rejected_set_limits"] == 1


def test_leaving_the_travel_window_latches_cart_limit_until_the_cart_is_back():
    rig = make_rig(rig={"plant": "crane"})
    window = 2560  # +-5 cm at 51200 counts/m
    replies(rig, SetLimits(6.0, -window, window))
    enable(rig)
    k = 0
    while rig.firmware.state is DriverState.ENABLED and k < 2000:
        cycle(rig, k, 3.0)
        k += 1
    assert rig.firmware.faults == FaultFlags.CART_LIMIT
    fault_t = rig.firmware.transitions[-1].t
    # Latched at the internal step the count left the window, not a SYNC later.
    truth = rig.truth_arrays()
    assert truth["sync_cart_counts"][truth["sync_t"] < fault_t].max() <= window
    assert rig.encoders.read(rig.stepper.x)[0] > window
    assert only(replies(rig, Control(ControlRequest.RESET_FAULT)), Status).state is DriverState.FAULT
    rig.stepper.x[:] = 0.0  # the operator pushes the cart back by hand
    assert only(replies(rig, Control(ControlRequest.RESET_FAULT)), Status).state is DriverState.IDLE


def test_enable_outside_the_window_latches_cart_limit_at_once():
    rig = make_rig(rig={"initial": {"x": 0.1, "theta": 0.0}})
    replies(rig, SetLimits(6.0, -100, 100))
    replies(rig, host_hello())
    status = only(replies(rig, Control(ControlRequest.ENABLE)), Status)
    assert status.state is DriverState.FAULT and status.faults == FaultFlags.CART_LIMIT


# -- e-stop and injected driver faults -------------------------------------------------------

@pytest.mark.parametrize("enabled", [False, True])
def test_estop_latches_in_any_state(enabled):
    rig = make_rig()
    if enabled:
        enable(rig)
        cycle(rig, 0, 2.0)
    status = only(replies(rig, EStop()), Status)
    assert status.state is DriverState.FAULT and status.faults == FaultFlags.ESTOP_COMMAND
    assert rig.firmware.motor_mode == st.BRAKE and rig.firmware.applied_force == 0.0
    assert only(replies(rig, Control(ControlRequest.RESET_FAULT)), Status).state is DriverState.IDLE


def test_injected_overcurrent_coasts_even_with_brake_configured():
    rig = make_rig(faults={"driver_fault": [{"at_s": 0.05, "fault": "OVERCURRENT"}]})
    enable(rig)
    for k in range(49):
        cycle(rig, k, 1.0)
    assert rig.firmware.state is DriverState.ENABLED
    cycle(rig, 49, 1.0)
    cycle(rig, 50, 1.0)
    assert rig.firmware.faults == FaultFlags.OVERCURRENT and rig.firmware.motor_mode == st.COAST
    assert rig.firmware.transitions[-1].t == pytest.approx(0.05)


def test_an_injected_estop_input_stays_latched_while_its_cause_lasts():
    rig = make_rig(faults={"driver_fault": [{"at_s": 0.01, "fault": "ESTOP_INPUT", "duration_s": 0.1}]})
    rig.advance_to(round(0.05 / rig.h))
    assert rig.firmware.faults == FaultFlags.ESTOP_INPUT
    rig.drain()
    assert only(replies(rig, Control(ControlRequest.RESET_FAULT)), Status).state is DriverState.FAULT
    rig.advance_to(round(0.12 / rig.h))
    rig.drain()  # the 100 ms heartbeat
    assert only(replies(rig, Control(ControlRequest.RESET_FAULT)), Status).state is DriverState.IDLE


def test_undervoltage_shows_in_power_and_heartbeats_come_every_100_ms():
    rig = make_rig(faults={"driver_fault": [{"at_s": 0.45, "fault": "UNDERVOLTAGE", "duration_s": 0.3}]},
                   driver={"supply_voltage_v": 24.0, "undervoltage_v": 17.5})
    rig.drain()
    rig.advance_to(round(1.0 / rig.h))
    out = rig.drain()
    powers = [m for m in out if isinstance(m, Power)]
    statuses = [m for m in out if isinstance(m, Status)]
    assert len(powers) == 10  # 0.1, 0.2, ... 1.0 s
    assert len(statuses) == 10 + 1  # heartbeats plus the fault change
    volts = [p.bus_voltage for p in powers]
    assert volts[:4] == [24.0] * 4 and volts[4:7] == [17.5] * 3 and volts[7:] == [24.0] * 3


def test_power_reports_the_motor_current_and_the_supply_sag():
    rig = make_rig(driver={"force_constant_n_per_a": 8.0, "supply_resistance_ohm": 0.5})
    enable(rig)
    cycle(rig, 0, 4.0)
    rig.advance_to(rig.step + 1)
    power = rig.power()
    assert power.motor_current == pytest.approx(0.5) and power.bus_voltage == pytest.approx(24.0 - 0.25)


# -- encoders --------------------------------------------------------------------------------

def _expected_counts(q: float, counts_per_unit: float, offset: int = 0) -> int:
    accumulated = math.floor(q * counts_per_unit + 0.5) + offset
    return (accumulated + 32768) % 65536 - 32768


def test_encoder_counts_are_the_nearest_count_of_the_true_coordinates():
    rng = np.random.default_rng(5)
    rig = make_rig(encoders={"pend_offset_counts": 1024})
    per_rad = 2048 / (2 * math.pi)
    for k in range(500):
        x, theta = rng.uniform(-0.6, 0.6), rng.uniform(-40.0, 40.0)  # many turns: the 16-bit wrap too
        rig.stepper.x[:2] = (x, theta)
        sensor = only(replies(rig, Sync(k)), Sensor)
        assert sensor.cart_counts == _expected_counts(x, 51200.0)
        assert sensor.pend_counts == _expected_counts(theta, per_rad, 1024)


def test_counts_exactly_at_half_a_count_round_up():
    rig = make_rig()
    rig.stepper.x[:2] = (2.5 / 51200.0, -0.5 * 2 * math.pi / 2048)
    sensor = only(replies(rig, Sync(1)), Sensor)
    assert (sensor.cart_counts, sensor.pend_counts) == (3, 0)


def test_zero_encoders_works_in_idle_only():
    rig = make_rig(rig={"initial": {"x": 0.1, "theta": 0.2}})
    before = only(replies(rig, Sync(0)), Sensor)
    assert before.cart_counts == 5120
    replies(rig, Control(ControlRequest.ZERO_ENCODERS))
    zeroed = only(replies(rig, Sync(1)), Sensor)
    assert (zeroed.cart_counts, zeroed.pend_counts) == (0, 0)
    enable(rig)
    rig.stepper.x[0] += 0.01
    replies(rig, Control(ControlRequest.ZERO_ENCODERS))  # ignored while ENABLED
    assert only(replies(rig, Sync(2)), Sensor).cart_counts == 512


def test_driver_time_is_the_rig_clock_at_the_latch():
    rig = make_rig()
    rig.advance_to(12345)
    assert only(replies(rig, Sync(0)), Sensor).driver_time_us == round(12345 * 100) % 4096


# -- power stage -----------------------------------------------------------------------------

def test_first_order_lag_follows_its_exact_step_response():
    rig = make_rig(driver={"lag_ms": 2.0}, output={"record_steps": True})
    enable(rig)
    cycle(rig, 0, 4.0)
    start = rig.step
    rig.advance_to(start + 100)
    arrays = rig.truth_arrays()
    force = arrays["step_motor_force"][start:start + 100]
    k = np.arange(1, 101)
    np.testing.assert_allclose(force, 4.0 * (1 - np.exp(-k * rig.h / 2e-3)), rtol=1e-12)


def test_deadband_and_hard_limit_shape_the_motor_force():
    rig = make_rig(driver={"deadband_n": 0.5, "hard_limit_n": 8.0, "force_limit_n": 8.0})
    enable(rig)
    for k, (command, motor) in enumerate([(0.3, 0.0), (-0.4, 0.0), (2.0, 1.5), (-3.0, -2.5), (12.0, 7.5)]):
        cycle(rig, k, command)
        rig.advance_to(rig.step + 1)
        assert rig.stepper.drive[st.MOTOR] == pytest.approx(motor)


def test_brake_opposes_the_cart_velocity_and_coast_gives_no_force():
    rig = make_rig(driver={"brake_damping_n_s_per_m": 25.0})
    rig.stepper.x[2] = 0.4  # cart moving at 0.4 m/s
    enable(rig)
    replies(rig, Control(ControlRequest.DISABLE))  # stop action BRAKE
    velocity = rig.stepper.x[2]
    rig.advance_to(rig.step + 1)
    assert rig.stepper.drive[st.MOTOR] == pytest.approx(-25.0 * velocity)  # from the velocity at the step's start
    rig2 = make_rig()
    rig2.stepper.x[2] = 0.4
    rig2.advance_to(5)  # boot: bridge off, coasting
    assert rig2.stepper.drive[st.MOTOR] == 0.0


# -- scenario --------------------------------------------------------------------------------

def test_impulse_push_and_parameter_change_happen_at_their_step():
    rig = make_rig(rig={"plant": "crane"}, output={"record_steps": True}, scenario=[
        {"kind": "impulse", "at_s": 0.01, "delta_rate": 0.7},
        {"kind": "push", "at_s": 0.02, "force_n": 2.0, "duration_s": 0.005},
        {"kind": "param", "at_s": 0.03, "name": "m", "value": 0.3},
    ])
    rig.advance_to(99)
    assert rig.stepper.x[3] == 0.0 and rig.stepper.P[1] == pytest.approx(0.095)
    rig.advance_to(100)
    assert rig.stepper.x[3] == pytest.approx(0.7)
    rig.advance_to(round(0.04 / rig.h))
    assert rig.stepper.P[list(rig.plant.params).index("m")] == 0.3
    truth = rig.truth_arrays()
    # The push is an external force: the cart's acceleration jumps by F / (M + m) while it lasts.
    v = truth["step_x"][:, 2]
    dv = np.diff(v) / rig.h
    pushing = (truth["step_t"][1:] > 0.02 + 1e-9) & (truth["step_t"][1:] <= 0.025 + 1e-9)
    assert dv[pushing].min() > 1.0 and abs(dv[~pushing & (truth["step_t"][1:] > 0.026)]).max() < 0.5


# -- the open-loop plant matches an offline simulation ------------------------------------------

def test_open_loop_hil_plant_matches_an_independent_offline_simulation():
    from scipy.integrate import solve_ivp

    import plants
    from tests.helpers import numeric_model

    rig = make_rig(rig={"initial": {"theta": 0.05}}, output={"record_steps": True})
    enable(rig)
    forces = [1.5 * math.sin(2 * math.pi * 2 * k / 1000) for k in range(300)]
    for k, force in enumerate(forces):
        cycle(rig, k, force)
    truth = rig.truth_arrays()
    step_t, step_x, motor = truth["step_t"], truth["step_x"], truth["step_motor_force"]
    # Independent of the generated code: sympy lambdify of M(q) q'' = F and scipy's RK45 with the
    # motor force the rig applied (piecewise constant per internal step).
    model = numeric_model(plants.get("cartpole"))
    P = np.array(plants.get("cartpole").param_vector())

    def rhs(t, x):
        index = min(int(t / rig.h + 1e-9), len(motor) - 1)
        acc = model.accelerations(x, np.array([motor[index]]), P)
        return np.concatenate([x[2:], acc])

    # Integrate step by step so the input's jumps fall on the integration boundaries.
    x = np.array([0.0, 0.05, 0.0, 0.0])
    expected = []
    for i in range(len(step_t)):
        sol = solve_ivp(rhs, (i * rig.h, (i + 1) * rig.h), x, rtol=1e-10, atol=1e-12)
        x = sol.y[:, -1]
        expected.append(x)
    np.testing.assert_allclose(step_x, np.array(expected), atol=1e-8)
    assert abs(step_x[:, 0]).max() > 0.005  # the input did move the cart


def test_hold_until_enabled_keeps_the_pendulum_where_the_hand_holds_it():
    """With rig.hold = until_enabled the initial state does not move until ENABLE, then falls."""
    rig = Rig(config_from_mapping({"rig": {"plant": "cartpole", "initial": {"theta": 0.1}, "hold": "until_enabled"}}))
    rig.boot()
    rig.advance_to(rig.step + 5000)  # 0.5 s held
    assert rig.stepper.x[1] == 0.1 and rig.stepper.x[3] == 0.0
    rig.handle(host_hello())
    rig.handle(Control(request=ControlRequest.ENABLE))
    rig.advance_to(rig.step + 2000)
    assert rig.stepper.x[1] > 0.1  # released: the upright pendulum falls
    assert rig.released_at == pytest.approx(0.5)


def _enabled_rig(doc: dict) -> Rig:
    rig = Rig(config_from_mapping(doc), record_truth=True)
    rig.boot()
    rig.handle(host_hello())
    rig.handle(Control(request=ControlRequest.ENABLE))
    rig.drain()
    return rig


def test_hold_until_driven_lets_go_at_the_first_command_with_a_force_not_at_enable_or_zero_force():
    rig = _enabled_rig({"rig": {"plant": "cartpole", "initial": {"theta": 0.1}, "hold": "until_driven"},
                        "output": {"record_steps": True}})
    for k in range(300):  # ARMED: COMMANDs of 0 N feed the watchdog, the hand still holds
        rig.handle(Sync(cycle=k))
        rig.handle(Command(cycle=k, force=0.0))
        rig.advance_to(rig.step + STEPS_PER_MS)
    assert rig.holding and rig.stepper.x[1] == 0.1
    rig.handle(Sync(cycle=300))
    rig.handle(Command(cycle=300, force=1.0))
    assert not rig.holding and rig.released_at == pytest.approx(0.3)
    rig.advance_to(rig.step + 1000)
    assert rig.stepper.x[1] != 0.1
    truth = rig.truth_arrays()
    # the step log has a row for every step, the held ones too, so step_t is rig time
    assert len(truth["step_t"]) == rig.step
    assert truth["step_t"][-1] == pytest.approx(rig.t)
    held = truth["step_t"] <= 0.3 + 1e-9
    assert np.all(truth["step_x"][held, 1] == 0.1) and np.all(truth["step_x"][~held, 1] != 0.1)
    assert truth["release_t"] == pytest.approx(0.3)


def test_the_scenario_clock_can_start_at_the_release():
    rig = _enabled_rig({"rig": {"plant": "cartpole", "initial": {"theta": 0.0}, "hold": "until_driven",
                                "scenario_clock": "release"},
                        "scenario": [{"kind": "impulse", "at_s": 0.2, "delta_rate": 0.5}]})
    rig.advance_to(rig.step + 5000)
    rig.release("test")
    t_release = rig.t
    rig.advance_to(rig.step + 1999)
    assert rig.stepper.x[3] == 0.0  # upright at rest: nothing moves before the impulse
    rig.advance_to(rig.step + 2)
    assert rig.stepper.x[3] != 0.0 and rig.t == pytest.approx(t_release + 0.2001)


def test_the_scenario_clock_can_start_as_the_pendulum_comes_upright():
    """A rig that swings itself up: the scenario counts from the first SYNC that finds the
    angle within 0.4 rad of upright, modulo a turn (here rising from 0.5 rad, a turn round)."""
    from hil.rig import UPRIGHT_RAD

    rig = _enabled_rig({"rig": {"plant": "cartpole", "initial": {"theta": 2 * math.pi + 0.5, "theta_dot": -2.0},
                                "hold": "none", "scenario_clock": "upright"},
                        "scenario": [{"kind": "impulse", "at_s": 0.01, "delta_rate": 5.0}]})
    came_up = None
    for k in range(200):
        before = rig.stepper.x[3]
        rig.handle(Sync(cycle=k))
        rig.handle(Command(cycle=k, force=0.0))
        if came_up is None and abs((rig.stepper.x[1] + math.pi) % (2 * math.pi) - math.pi) < UPRIGHT_RAD:
            came_up = rig.t
        rig.advance_to(rig.step + STEPS_PER_MS)
        if rig.stepper.x[3] - before > 4.0:  # the kick
            kicked = rig.t
            break
    else:
        raise AssertionError("no impulse")
    assert came_up is not None and kicked == pytest.approx(came_up + 0.01, abs=1.5e-3)
