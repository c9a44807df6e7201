"""The tracked minimum-time plan in the runtime: which law a rig config gets (the plan where
it fits the rig, the energy law otherwise, with the reason), the plan's file read back as it
was written, and in the loop the plan tracked from hanging, handing the swing to the energy
law when it ends without a catch.

The loop runs over a real python-can bus against the minimal responder (as
tests/test_swingup_runtime.py); the swing-up on the simulated physics is
tests/test_swingup_hil.py."""

from __future__ import annotations

import math
import shutil
import tomllib

import numpy as np
import pytest

from rtctl.config import ConfigError, config_from_mapping
from rtctl.controller.gains import TUNED_DIR
from rtctl.controller.swingup import TRACK_COLUMNS, load_swing_track
from rtctl.runtime.modes import Mode
from rtctl.runtime.swing import swing_plan
from tests.test_swingup_runtime import responder_loop
import plants

SHIPPED = TUNED_DIR / "cartpole-swingup.toml"


def _cfg(rate_hz: float = 1000.0, soft_limit: float = 0.42, **swingup):
    return config_from_mapping({"loop": {"rate_hz": rate_hz}, "safety": {"travel_soft_limit": soft_limit},
                                "swingup": {"gains": "tuned", **swingup}})


def _plan(cfg, force_limit: float = 6.0):
    return swing_plan(cfg, plants.get("cartpole"), force_limit, cfg.safety.travel_soft_limit)


def test_the_shipped_swingup_tracks_its_plan_at_the_rate_it_was_planned_for():
    plan = _plan(_cfg())
    track = plan.track
    assert track is not None and plan.no_track == ""
    assert track.rate_hz == 1000.0 and track.rows.shape[1] == len(TRACK_COLUMNS)
    assert len(track.rows) == round(track.horizon_s * track.rate_hz) + 1
    assert plan.first_handover_rad == track.handover_rad != plan.handover_rad
    # the plan's rows start hanging at rest and end upright at rest
    assert track.rows[0, :4] == pytest.approx([0.0, math.pi, 0.0, 0.0])
    assert track.rows[-1, :4] == pytest.approx([0.0, 0.0, 0.0, 0.0], abs=1e-6)
    assert np.max(np.abs(track.rows[:, 0])) < track.travel_limit_m


@pytest.mark.parametrize("rig, force, why", [
    ({"rate_hz": 500.0}, 6.0, "at 1000 Hz and loop.rate_hz is 500"),
    ({"soft_limit": 0.35}, 6.0, "beyond safety.travel_soft_limit = 0.35"),
    ({}, 5.0, "beyond this rig's clamp of 5"),
])
def test_a_plan_that_does_not_fit_the_rig_leaves_the_energy_law_or_is_refused(rig, force, why):
    plan = _plan(_cfg(**rig), force)
    assert plan.track is None and why in plan.no_track  # auto: the energy law, and why
    with pytest.raises(ConfigError, match="swingup.method = 'plan': ") as refused:
        _plan(_cfg(**rig, method="plan"), force)
    assert why in str(refused.value)


def test_method_energy_never_reads_the_plan():
    plan = _plan(_cfg(method="energy"))
    assert plan.track is None and plan.no_track == ""


def test_the_plan_file_reads_back_and_a_broken_one_is_named(tmp_path):
    shutil.copy(SHIPPED, tmp_path / "s.toml")
    doc = tomllib.loads(SHIPPED.read_text())
    rows_name = doc["swingup"]["plan"]["file"]
    shutil.copy(TUNED_DIR / rows_name, tmp_path / rows_name)
    track = load_swing_track(str(tmp_path / "s.toml"))
    assert track is not None and np.array_equal(track.rows, np.load(TUNED_DIR / rows_name)["rows"])
    # rows of the wrong shape
    np.savez(tmp_path / rows_name, rows=np.zeros((10, 5)))
    with pytest.raises(ValueError, match="9 columns"):
        load_swing_track(str(tmp_path / "s.toml"))
    # no rows file
    (tmp_path / rows_name).unlink()
    with pytest.raises(ValueError, match="cannot read its rows"):
        load_swing_track(str(tmp_path / "s.toml"))
    # through the config: the error names the key
    cfg = _cfg(gains=str(tmp_path / "s.toml"))
    with pytest.raises(ConfigError, match="swingup.gains: .*cannot read its rows"):
        _plan(cfg)
    # a table missing a key
    text = (tmp_path / "s.toml").read_text().replace("rate_filter_ms", "rate_filter")
    (tmp_path / "s.toml").write_text(text)
    with pytest.raises(ValueError, match=r"\[swingup.plan\] lacks rate_filter_ms"):
        load_swing_track(str(tmp_path / "s.toml"))


@pytest.fixture
def tracking_loop(tmp_path):
    loop, responder, events, close = responder_loop(tmp_path, rate_hz=1000.0, rate_limit_rad_s=1000.0)
    yield loop, responder, events
    close()


@pytest.mark.heavy
def test_the_loop_tracks_the_plan_then_swings_on_the_energy_law_when_it_ends_uncaught(tracking_loop):
    """The responder's pendulum stays hanging whatever the cart does: the plan runs to its
    end with no handover, and the energy law takes the swing on, within the clamp."""
    loop, responder, events = tracking_loop
    loop.command("arm")
    loop.run(duration_s=0.1)
    loop.command("swingup")
    assert loop.mode == Mode.SWINGING and loop.decision.tracking
    assert any(e.startswith("swinging up tracking the") for e in events), events
    horizon_cycles = len(loop.swing.track.rows)
    start = len(responder.commands)
    while loop.k - loop.swinging_since_k < horizon_cycles // 4:
        loop.run(duration_s=0.2)
    assert loop.mode == Mode.SWINGING and loop.decision.tracking
    forces = np.array(responder.commands[start:])
    assert np.any(np.abs(forces) > 1.0) and np.max(np.abs(forces)) <= loop.rig.input_limit
    while loop.k - loop.swinging_since_k <= horizon_cycles + 5:
        loop.run(duration_s=0.5)
    assert loop.mode == Mode.SWINGING and not loop.decision.tracking  # the plan ended: the energy law
    loop.command("stop")
    loop.listen(0.05)
    assert loop.mode == Mode.STOPPED and responder.commands[-1] == 0.0


def test_the_plan_moves_on_with_the_deadlines_a_loaded_loop_skipped(tracking_loop):
    """Under load the loop skips deadlines (loop.overrun_policy = skip) while the rig's time
    runs on: the plan's row is the deadline's, not the cycle count's."""
    from rtctl.controller.cycle_estimator import LAST_CYCLE
    from rtctl.runtime import decision_io as dio

    loop, responder, events = tracking_loop
    loop.command("arm")
    loop.run(duration_s=0.1)
    loop.command("swingup")
    loop.run(duration_s=0.05)
    d = loop.decision
    rows = loop.swing.track.rows
    start = int(d.io[dio.PLAN_START])

    def force_at(deadline: int) -> tuple[float, float]:
        io, est, kbuf = d.io.copy(), d._est.copy(), d._kbuf.copy()
        io[dio.MODE], io[dio.CYCLE], io[dio.DEADLINE] = int(Mode.SWINGING), est[LAST_CYCLE], deadline
        io[dio.PLAN_SEEN] = deadline  # this measurement's deviation taken already
        io[dio.PLAN_RATE_X] = io[dio.PLAN_RATE_THETA] = 0.0
        d._decide_entry(io, est, d._mats, kbuf, d._swing_plan)
        return io[dio.FORCE], io[dio.PLAN_OFFSET]

    x, theta = float(loop.xctl[loop.ix]), float(loop.xctl[loop.ith])
    for ahead in (200, 900, 1700):
        force, offset = force_at(start + ahead)
        r = rows[ahead]
        expected = r[4] - (r[5] * (x - r[0]) + r[6] * (theta - offset - r[1]))
        assert force == pytest.approx(max(-6.0, min(6.0, expected)), abs=1e-6), ahead


def test_the_plan_names_the_start_it_was_certified_from():
    track = _plan(_cfg()).track
    # the shipped cart-pole file names none: the box its check starts were drawn from
    assert (track.start_swing_rad, track.start_rate_rad_s) == (0.2, 0.5)
    assert track.outside_start(math.pi + 0.15, -0.4) is None
    assert track.outside_start(-math.pi - 0.15, 0.4) is None  # whichever turn it hangs at
    assert "0.25 rad from hanging at +0.00 rad/s, beyond the plan's start 0.2 rad, 0.5 rad/s" in (
        track.outside_start(math.pi - 0.25, 0.0))
    assert "beyond the plan's start" in track.outside_start(math.pi, 0.6)


def test_a_swing_from_beyond_the_plans_start_is_on_the_energy_law(tmp_path):
    """Hanging 0.25 rad off (inside the command's 0.3 rad window, beyond the plan's 0.2): the
    loop swings on the energy law and says why; from inside the box it tracks the plan."""
    from tests.test_swingup_runtime import HALF

    for offset_counts, tracked in ((82, False), (20, True)):
        loop, responder, events, close = responder_loop(tmp_path / str(offset_counts), rate_hz=1000.0)
        try:
            responder.pend_counts = -HALF + offset_counts
            loop.command("arm")
            loop.run(duration_s=0.1)
            loop.command("swingup")
            assert loop.mode == Mode.SWINGING and loop.decision.tracking == tracked
            swung = [e for e in events if e.startswith("swinging up")]
            if tracked:
                assert swung[0].startswith("swinging up tracking the"), swung
            else:
                assert "on the energy law (the pendulum 0.25 rad from hanging" in swung[0], swung
            loop.command("stop")
            loop.listen(0.05)
            assert loop.mode == Mode.STOPPED and responder.commands[-1] == 0.0
        finally:
            close()


def test_the_plan_starts_off_its_zero_only_as_far_as_the_travel_limit_leaves():
    track = _plan(_cfg()).track  # planned for the 0.42 m soft limit
    assert track.outside_start(math.pi, 0.0, 0.01, "x", 0.42) is None
    assert track.outside_start(math.pi, 0.0, -0.05, "x", 0.42) == (
        "x = -0.050, beyond the 0.02 off its zero the plan may start from")
    # an arm without a travel limit (the Furuta): anywhere, the dynamics do not depend on it
    assert track.outside_start(math.pi, 0.0, 1.5, "phi") is None
