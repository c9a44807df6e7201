"""The swing-up in the loop: the ``swingup`` command, the SWINGING mode's rules, the handover
judged on the angle modulo a turn with the estimate counted from upright again, a failed
catch swinging again a bounded number of times.

The loop runs over a real python-can bus (the in-process ``virtual`` interface) against the
minimal responder, whose encoder counts the test sets: the pendulum is wherever the test
puts it, so each rule is met exactly (the swing-up on the simulated physics is
tests/test_swingup_hil.py)."""

from __future__ import annotations

import math
import uuid

import can
import numpy as np
import pytest

import firmware_protocol as fp
from rtctl.config import ConfigError, config_from_mapping
from rtctl.controller.gains import TUNED_DIR
from rtctl.controller.cycle_estimator import CycleEstimator, history_length, rebase_turns
from rtctl.controller.estimate import design_kalman
from rtctl.runtime.link import CanLink
from rtctl.runtime.loop import ControlLoop
from rtctl.runtime.modes import CommandRefused, Mode
from rtctl.responder import MinimalResponder
from tests.wall_clock import LOGIC_NOT_TIMING
import plants

TURN = 2048  # counts a revolution
HALF = TURN // 2
RAD = 2 * math.pi / TURN


def responder_loop(tmp_path, rate_hz: float = 500.0, **swingup):
    """A loop over the in-process python-can bus against the minimal responder, the pendulum
    hanging: (loop, responder, its events, close). The swing's budget is wall time: 300 s
    unless a test judges it, so that a loaded machine does not run it out mid-test."""
    swingup = {"budget_s": 300.0, **swingup}
    channel = f"test-{uuid.uuid4().hex}"
    sections = {"transport": {"interface": "virtual", "channel": channel}, "controller": {"gains": "tuned"},
                "loop": {"rate_hz": rate_hz, **LOGIC_NOT_TIMING},
                "telemetry": {"path": str(tmp_path / "runs"), "ring_rows": 1 << 15},
                "swingup": {"gains": "tuned", **swingup}}
    if swingup.get("gains") == "":
        sections.pop("swingup")
    cfg = config_from_mapping(sections)
    responder = MinimalResponder(can.Bus(interface="virtual", channel=channel), pend_counts=-HALF)
    link = CanLink(cfg.transport, 0, bus=can.Bus(interface="virtual", channel=channel))
    serving = responder.start_thread()
    loop = ControlLoop(cfg, link)
    events: list[str] = []
    loop.on_event = events.append
    loop.handshake()

    def close():
        responder.stop()
        serving.join(2.0)
        link.close()
        responder.bus.shutdown()
    return loop, responder, events, close


@pytest.fixture
def swing(tmp_path):
    # the responder's pendulum moves in jumps the test makes: its rate estimate spikes at
    # each, so the swing's rate bound is set out of the way where a test does not judge it
    loop, responder, events, close = responder_loop(tmp_path, rate_limit_rad_s=1000.0)
    yield loop, responder, events
    close()


def _at(loop, responder, counts: int, seconds: float = 0.1) -> None:
    """The pendulum at ``counts`` (a jump the unwrapper follows: under half a turn), held."""
    responder.pend_counts = counts
    loop.run(duration_s=seconds)


# from hanging round towards -2 pi, ending 93 counts (0.285 rad) short of upright: outside the
# handover window (0.252 rad) by more than a few periods of the jumps' rate estimate carry it
_APPROACH = (-1300, -1600, -1800, *range(-1850, -1956, -15), -1955)


def _swinging(loop, responder) -> None:
    loop.command("arm")
    loop.run(duration_s=0.1)
    loop.command("swingup")
    assert loop.mode == Mode.SWINGING


def test_the_estimate_is_counted_from_upright_again_by_whole_turns():
    plant = plants.get("cartpole")
    kf = design_kalman(plant, 1e-3, np.array([1e-4, RAD]))
    est = CycleEstimator(kf, 2, diff_alpha=0.2, rate_hz=1000.0, use_kalman=True, history=history_length(4),
                         encoders=((0, 1e-4, 0, 16), (1, RAD, 0, 16, TURN)))
    j = 0
    for counts in (-HALF, -1400, -1800, -2040):  # hanging, then over the top: one turn round
        j += 1
        est.fold_counts(0, counts, j)
    assert est.y[1] == pytest.approx(-2040 * RAD)
    before = (est.xm[1], est.xdiff[1], est.y_prev[1])
    assert rebase_turns(est.state, 1, -1.0)
    assert est.y[1] == pytest.approx(8 * RAD)  # 8 counts short of upright, counted from upright
    for now, then in zip((est.xm[1], est.xdiff[1], est.y_prev[1]), before):
        assert now == pytest.approx(then + 2 * math.pi)
    est.fold_counts(0, -2045, j + 1)  # the next count goes on from there, not from a turn away
    assert est.y[1] == pytest.approx(3 * RAD)
    assert not rebase_turns(est.state, 0, 1.0)  # the cart's channel counts no turns: nothing changes
    assert est.y[0] == 0.0


def test_swingup_needs_a_swingup_in_the_config_and_the_pendulum_hanging(tmp_path):
    loop, responder, events, close = responder_loop(tmp_path, gains="")
    try:
        loop.command("arm")
        loop.run(duration_s=0.1)
        with pytest.raises(CommandRefused, match=r"names no swing-up \(set \[swingup\] gains"):
            loop.command("swingup")
        assert loop.mode == Mode.ARMED
    finally:
        close()
    loop, responder, events, close = responder_loop(tmp_path)
    try:
        responder.pend_counts = 3  # upright: nothing to swing up
        loop.command("arm")
        loop.run(duration_s=0.1)
        with pytest.raises(CommandRefused, match=r"3\.1\d rad from hanging \(at most 0\.3: swingup\.hanging_window_rad"):
            loop.command("swingup")
        assert loop.mode == Mode.ARMED
    finally:
        close()


def test_a_config_naming_a_swingup_for_another_plant_or_a_missing_file_is_refused(tmp_path):
    with pytest.raises(ConfigError, match="swingup.gains: crane declares no swinging pendulum"):
        config_from_mapping({"rig": {"plant": "crane"}, "swingup": {"gains": "tuned"}})
    cfg = config_from_mapping({"swingup": {"gains": str(tmp_path / "none.toml")}})
    with pytest.raises(ConfigError, match="swingup.gains: .*none.toml not found"):
        ControlLoop(cfg, link=None)


def test_swinging_drives_within_the_clamp_and_stop_ends_it(swing):
    loop, responder, events = swing
    _swinging(loop, responder)
    start = len(responder.commands)
    loop.run(duration_s=0.3)
    forces = np.array(responder.commands[start:])
    assert len(forces) > 10 and np.any(forces != 0.0)  # the swing-up law pushes the cart (any load)
    assert np.max(np.abs(forces)) <= loop.rig.input_limit
    loop.command("stop")
    loop.listen(0.05)
    assert loop.mode == Mode.STOPPED and responder.state != fp.DriverState.ENABLED
    assert responder.commands[-1] == 0.0


def test_the_handover_is_judged_modulo_a_turn_and_a_failed_catch_swings_again_then_trips(swing):
    loop, responder, events = swing
    _swinging(loop, responder)
    retries = loop.swing.retries
    handover = loop.swing.handover_rad
    assert retries == 3 and 0.2 < handover < 0.3
    for counts in _APPROACH:  # round towards -2 pi, in steps the estimate cannot jump the window with
        _at(loop, responder, counts)
        assert loop.mode == Mode.SWINGING, counts
    assert abs(_APPROACH[-1] + TURN) * RAD > handover + 0.03
    _at(loop, responder, -1975)  # 73 counts from upright, a turn round: inside the window, and
    # the jump's rate estimate (~4 rad/s) is energy enough to reach upright
    assert loop.mode == Mode.RUNNING
    caught = [e for e in events if e.startswith("caught at cycle")]
    assert caught and "from the swing" in caught[-1] and "-1 turn)" in caught[-1], caught
    assert loop.xctl[loop.ith] == pytest.approx(73 * RAD, abs=0.02)  # the law sees it from upright
    for failure in range(retries):
        _at(loop, responder, -1975 + 227)  # falls to 300 counts (0.92 rad): beyond twice the window
        assert loop.mode == Mode.SWINGING, failure
        assert f"swinging again, {retries - failure - 1} more failure" in events[-1]
        _at(loop, responder, -1975)  # round again: caught again, now in the same turn
        assert loop.mode == Mode.RUNNING
        assert "turn" not in [e for e in events if e.startswith("caught at cycle")][-1]
    _at(loop, responder, -1975 + 227)  # no retry left: the angle window trips, as in any run
    assert loop.mode == Mode.FAULT
    assert "outside the window" in loop.supervisor.fault.reason


def test_swinging_does_not_spin_the_pendulum_round(swing):
    loop, responder, events = swing
    _swinging(loop, responder)
    for counts in (-1400, -1800, -2200, -2600, -3000):  # over the top in one jump: never in the window
        _at(loop, responder, counts)
        assert loop.mode == Mode.SWINGING
    _at(loop, responder, -3100)  # beyond a turn and a half from upright
    assert loop.mode == Mode.FAULT
    assert "more than 9.42 rad from upright (the pendulum is spinning)" in loop.supervisor.fault.reason


def test_swinging_faster_than_its_energy_allows_trips(tmp_path):
    loop, responder, events, close = responder_loop(tmp_path)
    try:
        _swinging(loop, responder)
        limit = loop.swing.rate_limit
        assert 9.0 < limit < 13.0  # 1.5 x the bottom rate at the swing's target energy
        _at(loop, responder, -HALF + 3, 0.2)  # a small move: slower than the bound
        assert loop.mode == Mode.SWINGING
        _at(loop, responder, -HALF + 300)  # a jump: the rate estimate beyond it
        assert loop.mode == Mode.FAULT
        assert "swinging: theta moving at" in loop.supervisor.fault.reason
        assert "(the swing overshot its energy)" in loop.supervisor.fault.reason
    finally:
        close()


def test_a_swing_not_caught_within_its_budget_trips(tmp_path):
    loop, responder, events, close = responder_loop(tmp_path, budget_s=1.0)
    try:
        _swinging(loop, responder)
        loop.run(duration_s=0.8)
        assert loop.mode == Mode.SWINGING
        loop.run(duration_s=1.0)
        assert loop.mode == Mode.FAULT
        assert "not swung up and caught within 1 s of swingup" in loop.supervisor.fault.reason
    finally:
        close()


def test_the_budget_counts_the_deadlines_a_loaded_loop_skips(tmp_path):
    """Wall time, not cycles run: a loop that skipped the budget's deadlines has used it up."""
    loop, responder, events, close = responder_loop(tmp_path, budget_s=5.0)
    try:
        _swinging(loop, responder)
        loop.run(duration_s=0.1)
        assert loop.mode == Mode.SWINGING
        loop.deadlines += loop.swing_budget_cycles  # as if the loop had skipped 5 s of deadlines
        loop.run(duration_s=0.05)
        assert loop.mode == Mode.FAULT
        assert "not swung up and caught within 5 s of swingup" in loop.supervisor.fault.reason
    finally:
        close()


def test_the_cart_soft_limit_holds_while_swinging(swing):
    loop, responder, events = swing
    _swinging(loop, responder)
    responder.cart_counts = int(0.45 * loop.cfg.encoders.cart_counts_per_m)  # beyond the 0.42 m soft limit
    loop.run(duration_s=0.2)
    assert loop.mode == Mode.FAULT and "beyond the soft limit" in loop.supervisor.fault.reason


@pytest.mark.heavy
def test_inside_the_window_without_the_energy_to_reach_upright_the_swing_goes_on(swing):
    """A pendulum that comes into the window too slowly must be lifted by the cart: the law
    carried the cart past the rail from such a handover (docs/swing-up.md), so it swings on."""
    loop, responder, events = swing
    _swinging(loop, responder)
    for counts in _APPROACH:
        _at(loop, responder, counts)
    for counts in range(_APPROACH[-1] - 1, -1990, -1):  # a count at a time: inside the window, slowly
        _at(loop, responder, counts, 0.05)
        assert loop.mode == Mode.SWINGING, counts
    assert abs(loop.xctl[loop.ith] + TURN * RAD) < loop.swing.handover_rad  # inside the window all along
    _at(loop, responder, -2005)  # a jump: the rate, and with it the energy, to reach upright
    assert loop.mode == Mode.RUNNING


def _swingup_file_with_band(tmp_path, lead_s: float, band_rad: float) -> str:
    """The shipped swing-up file (and its plan) with the law's catch band replaced."""
    import shutil
    import tomllib

    import tomli_w

    shipped = TUNED_DIR / "cartpole-swingup.toml"
    doc = tomllib.loads(shipped.read_text())
    doc["swingup"]["catch"]["tuned"].update(lead_s=lead_s, band_rad=band_rad)
    shutil.copy(shipped.with_name(doc["swingup"]["plan"]["file"]), tmp_path / doc["swingup"]["plan"]["file"])
    path = tmp_path / "swingup.toml"
    path.write_bytes(tomli_w.dumps(doc).encode())
    return str(path)


@pytest.mark.parametrize("lead_s, band_rad, caught", [(0.28, 0.205, True), (0.01, 0.01, False)])
def test_the_decision_hands_over_only_inside_the_controllers_catch_band(tmp_path, lead_s, band_rad, caught):
    """The same approach into the window with the energy to reach upright (73 counts short,
    the jump's rate decaying from ~4 rad/s): caught inside the shipped band; a band that asks
    the angle itself within 0.01 rad keeps it swinging."""
    path = _swingup_file_with_band(tmp_path, lead_s, band_rad)
    loop, responder, events, close = responder_loop(tmp_path, gains=path, rate_limit_rad_s=1000.0)
    try:
        assert loop.swing.band.band_rad == pytest.approx(band_rad)
        _swinging(loop, responder)
        assert f"the angle {lead_s:.2f} s ahead within {band_rad:.2f} rad" in events[-1], events[-1]
        for counts in _APPROACH:
            _at(loop, responder, counts)
        _at(loop, responder, -1975, 0.3)  # inside the window, the jump's rate decaying
        assert (loop.mode == Mode.RUNNING) == caught, loop.mode
        if not caught:  # the swing goes on: the chain was never handed a pendulum it cannot stop
            assert loop.mode == Mode.SWINGING
            assert not [e for e in events if e.startswith("caught at cycle")]
    finally:
        close()
