"""The compiled cycle decision (rtctl.runtime.cycle_decision): the serial frame entry and the
CAN payload entry decide alike, each builds its transport's COMMAND, an entry declines without
changing anything, older SENSORs are folded without a
decision and stale ones ignored, the law's force is the kernel's, and every check trips
with its code and the supervisor's wording."""

from __future__ import annotations

import numpy as np
import pytest

import firmware_protocol as fp
from rtctl.runtime import cycle_decision as cd
from rtctl.runtime import decision_io as dio
from rtctl.config import config_from_mapping
from rtctl.runtime.cycle_decision import OFFER_DECIDED, OFFER_DECLINED, OFFER_TAKEN
from rtctl.runtime.loop import ControlLoop, Mode

NODE = 0


def _loop(cart_counts_per_m: float = 51200.0, **loop_section) -> ControlLoop:
    cfg = config_from_mapping({"controller": {"gains": "tuned"}, "loop": {"rate_hz": 500.0, **loop_section},
                               "encoders": {"cart_counts_per_m": cart_counts_per_m}})
    return ControlLoop(cfg, link=None)  # the decision alone: no cycle runs, the link is never used


def _sensor(cycle: int, cart: int = 0, pend: int = 0, state: fp.DriverState = fp.DriverState.ENABLED) -> fp.Sensor:
    return fp.Sensor(cycle=cycle, cart_counts=cart, pend_counts=pend, driver_time_us=cycle % 4096, state=state,
                     command_missed=False, watchdog_armed=True)


def _prepare(loop: ControlLoop, mode: Mode, cycle: int, *, expect_enabled: bool = False,
             ref: float = 0.0, ref_caught: float = 0.0) -> None:
    loop.decision.prepare(int(mode), cycle, cycle % 65536, expect_enabled, ref, ref_caught)


def _offer(loop: ControlLoop, sensor: fp.Sensor) -> int:
    """``sensor`` offered as it comes over CAN (its data bytes): the decision's code when it
    decided the cycle, else DECLINED."""
    offered = loop.decision.offer_payload(fp.encode_can(sensor, NODE).data)
    return loop.decision.code if offered == OFFER_DECIDED else dio.DECLINED


def _snapshot(loop: ControlLoop) -> tuple[np.ndarray, ...]:
    return loop.decision.io.copy(), loop.estimator.state.copy(), loop.buf.copy()


def test_the_frame_and_the_payload_entries_decide_alike_and_each_reply_is_its_transports_command():
    # a fine cart encoder (32768 counts = 0.16 m), so its 16-bit count wraps inside the soft limit
    by_frame, by_payload = _loop(cart_counts_per_m=200_000.0), _loop(cart_counts_per_m=200_000.0)
    rng = np.random.default_rng(7)
    cart, pend = 32000, 3
    for k in range(60):
        cart = (cart + int(rng.integers(-40, 120)) + 32768) % 65536 - 32768
        pend = int(np.clip(pend + rng.integers(-3, 4), -30, 30))
        sensor = _sensor(k, cart, pend)
        for loop in (by_frame, by_payload):
            _prepare(loop, Mode.RUNNING, k, ref=0.01)
        assert by_frame.decision.offer_frame(fp.encode_serial(sensor, NODE)) == OFFER_DECIDED
        assert by_payload.decision.offer_payload(fp.encode_can(sensor, NODE).data) == OFFER_DECIDED
        assert by_payload.decision.code == by_frame.decision.code == dio.SEND
        for a, b in zip(_snapshot(by_frame), _snapshot(by_payload)):
            np.testing.assert_array_equal(a[:dio.FRAME_LENGTH], b[:dio.FRAME_LENGTH])
        force = by_frame.decision.io[dio.FORCE]
        assert bytes(by_frame.decision.reply) == fp.encode_serial(fp.Command(cycle=k, force=force), NODE)
        assert bytes(by_payload.decision.reply) == bytes(fp.encode_can(fp.Command(cycle=k, force=force), NODE).data)
    assert abs(force) > 0.0  # the law acted (the wrap is a metre-scale jump if unwrapped wrongly)


def test_the_force_is_the_kernels_at_the_estimate():
    loop = _loop()
    _prepare(loop, Mode.RUNNING, 0)
    _offer(loop, _sensor(0, 0, 0))
    _prepare(loop, Mode.RUNNING, 1, ref=0.05)
    before = loop.buf.copy()
    _offer(loop, _sensor(1, 512, 6))
    work = before.copy()
    work[loop.o_ref] = 0.05
    status, after = loop.kernel.evaluate(work, loop.xctl)
    assert status == loop.decision.io[dio.KERNEL_STATUS] == 0
    assert loop.decision.io[dio.FORCE] == after[loop.o_tau] != 0.0
    np.testing.assert_array_equal(loop.buf, after)


@pytest.mark.parametrize("frame", [
    fp.encode_serial(_sensor(9), NODE + 1),               # for another node
    fp.encode_serial(_sensor(9), NODE)[:-3] + b"\x01\x02\x00",  # CRC broken
    fp.encode_serial(_sensor(9), NODE) * 2,               # two frames in one read
    fp.encode_serial(fp.Sync(cycle=9), NODE),             # not a SENSOR
    b"",
], ids=["other-node", "bad-crc", "two-frames", "not-a-sensor", "empty"])
def test_the_frame_entry_declines_anything_else_and_changes_nothing(frame):
    loop = _loop()
    _prepare(loop, Mode.RUNNING, 9)
    before = _snapshot(loop)
    assert loop.decision.offer_frame(frame) == OFFER_DECLINED
    assert loop.decision.reply is None and loop.decision.code == dio.DECLINED
    for a, b in zip(before, _snapshot(loop)):
        np.testing.assert_array_equal(a, b)


_SENSOR_DATA = bytes(fp.encode_can(_sensor(9), NODE).data)


@pytest.mark.parametrize("data", [
    _SENSOR_DATA[:4],                                   # too short
    _SENSOR_DATA + b"\x00",                             # too long
    _SENSOR_DATA[:7] + b"\xf0",                         # state = 3: outside the DBC's range
    bytearray(),
], ids=["short", "long", "state-out-of-range", "empty"])
def test_the_payload_entry_declines_what_is_not_a_sensor_and_changes_nothing(data):
    loop = _loop()
    _prepare(loop, Mode.RUNNING, 9)
    before = _snapshot(loop)
    assert loop.decision.offer_payload(data) == OFFER_DECLINED
    assert loop.decision.reply is None and loop.decision.code == dio.DECLINED
    for a, b in zip(before, _snapshot(loop)):
        np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize("wire", ["serial", "can"])
def test_a_decision_held_back_for_the_loops_checks_decides_but_leaves_the_command_to_the_loop(wire):
    loop = _loop()
    loop.decision.prepare(int(Mode.RUNNING), 9, 9, False, 0.0, 0.0, may_reply=False)
    offered = (loop.decision.offer_frame(fp.encode_serial(_sensor(9), NODE)) if wire == "serial"
               else loop.decision.offer_payload(_SENSOR_DATA))
    assert offered == OFFER_DECIDED and loop.decision.code == dio.SEND
    assert loop.decision.reply is None and not loop.decision.sent_frame


def test_an_older_sensor_is_folded_without_deciding_and_a_stale_one_changes_nothing():
    loop = _loop(sensor_delay_cycles=1)  # cycle k waits for SENSOR(k-1)
    _prepare(loop, Mode.ARMED, 10)
    assert loop.decision.offer_frame(fp.encode_serial(_sensor(7, cart=10), NODE)) == OFFER_TAKEN  # 3 cycles old: late
    io = loop.decision.io
    assert io[dio.FOLDED] == 1 and io[dio.LATE] == 1 and loop.decision.reply is None
    assert loop.estimator.last_cycle == 7
    before = _snapshot(loop)
    assert loop.decision.offer_frame(fp.encode_serial(_sensor(6, cart=99), NODE)) == OFFER_TAKEN  # older still: stale
    after = _snapshot(loop)
    assert after[0][dio.STALE] == 1
    for a, b in zip(before[1:], after[1:]):
        np.testing.assert_array_equal(a, b)
    assert loop.decision.offer_frame(fp.encode_serial(_sensor(9, cart=12), NODE)) == OFFER_DECIDED  # the one it waits for
    assert loop.decision.code == dio.SEND and io[dio.AGE] == 1 and loop.estimator.last_cycle == 9
    assert bytes(loop.decision.reply) == fp.encode_serial(fp.Command(cycle=10, force=0.0), NODE)


@pytest.mark.parametrize(("mode", "sensor", "expect_enabled", "trip", "words"), [
    (Mode.ARMED, _sensor(0, state=fp.DriverState.FAULT), False, dio.TRIP_DRIVER_FAULT, "driver fault: unspecified"),
    (Mode.RUNNING, _sensor(0, state=fp.DriverState.IDLE), True, dio.TRIP_DRIVER_NOT_ENABLED,
     "driver left ENABLED (now IDLE)"),
    (Mode.ARMED, _sensor(0, cart=25600), False, dio.TRIP_CART_LIMIT, "x at +0.500 m beyond the soft limit"),
    (Mode.RUNNING, _sensor(0, pend=250), False, dio.TRIP_ANGLE_WINDOW, "theta at +0.767 rad outside the window"),
])
def test_each_check_trips_with_its_code_no_command_and_the_supervisors_words(mode, sensor, expect_enabled, trip,
                                                                            words):
    loop = _loop()
    _prepare(loop, mode, 0, expect_enabled=expect_enabled)
    assert loop.decision.offer_frame(fp.encode_serial(sensor, NODE)) == OFFER_DECIDED
    io = loop.decision.io
    assert loop.decision.code == dio.TRIPPED and io[dio.TRIP] == trip
    assert io[dio.FORCE] == 0.0 and loop.decision.reply is None
    fault = loop.supervisor.decision_trip(int(io[dio.TRIP]), 0, x=loop.xctl[loop.ix], theta=loop.xctl[loop.ith],
                                          kernel_status=int(io[dio.KERNEL_STATUS]),
                                          driver_state=int(io[dio.LAST_STATE]), driver_faults="")
    assert fault.reason.startswith(words)


def test_armed_does_not_check_the_pendulum_window():
    loop = _loop()
    _prepare(loop, Mode.ARMED, 0)
    assert _offer(loop, _sensor(0, pend=250)) == dio.SEND
    assert loop.decision.io[dio.FORCE] == 0.0


def test_the_catch_starts_the_law_from_zero_integrators_at_the_catch_reference():
    loop = _loop()
    loop.buf[loop.o_chi:loop.o_chi + loop.plant.n2] = 7.0
    _prepare(loop, Mode.CATCHING, 0, ref=0.3, ref_caught=0.02)
    assert _offer(loop, _sensor(0, pend=200)) == dio.SEND  # 0.61 rad: not yet
    assert loop.decision.io[dio.CAUGHT] == 0.0 and loop.decision.io[dio.MODE] == Mode.CATCHING
    loop.estimator.restart()  # the next SENSOR starts the estimate at rest, upright
    _prepare(loop, Mode.CATCHING, 1, ref=0.3, ref_caught=0.02)
    _offer(loop, _sensor(1, pend=0))
    io = loop.decision.io
    assert io[dio.CAUGHT] == 1.0 and io[dio.MODE] == Mode.RUNNING
    assert loop.buf[loop.o_ref] == 0.02
    expected = loop.buf.copy()
    expected[loop.o_chi:loop.o_chi + loop.plant.n2] = 0.0
    expected[loop.o_ref] = 0.02
    status, after = loop.kernel.evaluate(expected, loop.xctl)  # the law from zero integrators
    assert io[dio.FORCE] == after[loop.o_tau]


@pytest.mark.parametrize("delay", [0, 1])
def test_without_a_new_sensor_the_estimate_is_carried_on_and_a_command_goes_only_with_one(delay):
    loop = _loop(sensor_delay_cycles=delay)
    _prepare(loop, Mode.ARMED, 0)
    assert loop.decision.decide_now() == dio.NO_SEND  # no estimate yet: nothing to act on
    _offer(loop, _sensor(0, cart=100))
    _prepare(loop, Mode.ARMED, 3)
    assert loop.decision.decide_now() == dio.SEND
    assert loop.decision.io[dio.AGE] == 3 and loop.decision.io[dio.FOLDED] == 0


def test_an_unknown_trip_code_is_an_error_not_a_reason():
    loop = _loop()
    with pytest.raises(ValueError, match="no such trip code: 99"):
        loop.supervisor.decision_trip(99, 0, x=0.0, theta=0.0, kernel_status=0, driver_state=0, driver_faults="")


def test_the_generated_module_imports_the_kernel_and_the_template_must_have_its_placeholder(tmp_path, monkeypatch):
    loop = _loop()
    source = cd.decision_source(loop.kernel.module.__name__)
    assert f"from {loop.kernel.module.__name__} import step as kernel_step" in source
    assert "kernel_step = None" not in source
    broken = tmp_path / "template.py"
    broken.write_text("kernel_step = something_else\n")
    monkeypatch.setattr(cd, "_TEMPLATE", broken)
    with pytest.raises(RuntimeError, match="placeholder block"):
        cd.decision_source("anything")


def test_a_rehearsal_runs_the_whole_decision_and_changes_nothing_the_loop_sees():
    loop = _loop()
    _prepare(loop, Mode.RUNNING, 3)
    assert loop.decision.offer_frame(fp.encode_serial(_sensor(3, 100, 4), NODE)) == OFFER_DECIDED
    reply = bytes(loop.decision.reply)
    before = _snapshot(loop)
    loop.decision.rehearse()
    for a, b in zip(before, _snapshot(loop)):
        np.testing.assert_array_equal(a, b)
    assert bytes(loop.decision.reply) == reply  # the frame the link would write is untouched
    scratch_io = loop.decision._rehearsal[0]
    assert scratch_io[dio.FRAME_LENGTH] > 0 and scratch_io[dio.MODE] == Mode.RUNNING  # decoded, decided, framed


def test_a_pendulum_held_still_by_hand_is_caught_and_the_kalman_filter_starts_there():
    """Held at 33 counts (0.101 rad) for two seconds, the model says it must fall: the
    Kalman estimate alone believes the pendulum is falling (before the push detection it
    drifted to 0.138 rad, out of the 0.12 rad catch window; with it, it is pushed back
    again and again and still sees a falling rate). The catch is judged on the model-free
    estimate, and the filter starts from it."""
    loop = _loop()
    for k in range(1000):  # ARMED at 500 Hz: 2 s held
        _prepare(loop, Mode.ARMED, k)
        _offer(loop, _sensor(k, pend=33))
    # the model-based estimate does not describe a held pendulum: falling, and pushed back
    assert loop.estimator.xm[1] > 0.104 and loop.estimator.xm[3] > 0.1 and loop.estimator.pushes >= 3
    assert abs(loop.xctl[1] - 33 * 2 * np.pi / 2048) < 1e-9 and loop.xctl[3] == 0.0  # what the loop sees
    _prepare(loop, Mode.CATCHING, 1000)
    _offer(loop, _sensor(1000, pend=33))
    io = loop.decision.io
    assert io[dio.CAUGHT] == 1.0 and io[dio.FORCE] != 0.0
    np.testing.assert_allclose(loop.estimator.xm[:2], [0.0, 33 * 2 * np.pi / 2048])


def _dead_zone(command: float, deadband: float) -> float:
    """What a motor with a dead zone gives for ``command`` (the HIL rig's DRIVE model)."""
    return float(np.sign(command) * max(abs(command) - deadband, 0.0))


def _history_force(loop: ControlLoop, k: int) -> float:
    from rtctl.controller import cycle_estimator as ce
    s = loop.estimator.state
    return float(s[int(s[ce.O_HIST]) + (k % int(s[ce.HIST])) * int(s[ce.M])])


def test_through_the_dead_zone_the_motor_gives_the_law_s_force_and_zero_stays_zero():
    through = cd_template_through_deadband()
    d, ramp, limit = 0.05, 0.025, 6.0
    for force in (-5.0, -0.3, -0.026, 0.026, 0.1, 1.0, 5.9):
        wire = through(force, d, ramp, limit)
        assert _dead_zone(wire, d) == pytest.approx(force, abs=1e-12), force
    assert through(0.0, d, ramp, limit) == 0.0
    assert through(6.0, d, ramp, limit) == 6.0 and through(-6.0, d, ramp, limit) == -6.0  # within the limit
    # the ramp is continuous at its ends, and odd
    assert through(ramp, d, ramp, limit) == pytest.approx(ramp + d)
    assert through(-0.01, d, ramp, limit) == -through(0.01, d, ramp, limit)
    assert all(through(f, 0.0, 0.0, limit) == f for f in (-1.0, 0.0, 0.3))  # none: the law's force


def cd_template_through_deadband():
    """The compiled decision's own function (the generated module copies the template)."""
    loop = _loop()
    return cd.load_decision_module(loop.kernel).through_deadband


def test_with_a_dead_zone_the_command_steps_over_it_and_the_estimator_models_the_law_s_force():
    plain = _loop()
    cfg = config_from_mapping({"controller": {"gains": "tuned", "deadband_n": 0.05}, "loop": {"rate_hz": 500.0}})
    comp = ControlLoop(cfg, link=None)
    for loop in (plain, comp):
        _prepare(loop, Mode.RUNNING, 0)
        _offer(loop, _sensor(0, 0, 0))
        _prepare(loop, Mode.RUNNING, 1, ref=0.01)
        assert _offer(loop, _sensor(1, 20, 0)) == dio.SEND
    law = plain.decision.io[dio.FORCE]
    assert 0.025 < abs(law) < 5.0  # beyond the ramp (the whole dead zone is added), inside the limit
    assert comp.decision.io[dio.FORCE] == pytest.approx(law + np.sign(law) * 0.05, abs=1e-12)
    assert _dead_zone(comp.decision.io[dio.FORCE], 0.05) == pytest.approx(law, abs=1e-12)
    assert _history_force(comp, 1) == _history_force(plain, 1) == law  # the model's input: what the motor gives


def test_with_a_dead_zone_a_trip_and_a_loop_not_balancing_still_command_zero():
    cfg = config_from_mapping({"controller": {"gains": "tuned", "deadband_n": 0.2}, "loop": {"rate_hz": 500.0}})
    loop = ControlLoop(cfg, link=None)
    _prepare(loop, Mode.ARMED, 0)
    assert _offer(loop, _sensor(0, 512, 6)) == dio.SEND
    assert loop.decision.io[dio.FORCE] == 0.0  # armed: no law, and no dead zone stepped over
    _prepare(loop, Mode.RUNNING, 1)
    assert _offer(loop, _sensor(1, 0, 250)) == dio.TRIPPED  # outside the pendulum window
    assert loop.decision.io[dio.FORCE] == 0.0 and loop.decision.reply is None


def test_a_dead_zone_as_wide_as_the_input_limit_is_refused_by_name():
    from rtctl.config import ConfigError
    cfg = config_from_mapping({"controller": {"gains": "tuned", "deadband_n": 6.0}, "loop": {"rate_hz": 500.0}})
    with pytest.raises(ConfigError, match="controller.deadband_n = 6 must be below the input limit 6 N"):
        ControlLoop(cfg, link=None)
