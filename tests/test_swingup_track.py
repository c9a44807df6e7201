"""The swing-up that tracks the minimum-time plan: the plan within its tightened bounds from
hanging to upright, the tracking law on the state as the loop measures it, the tracker
following the plan and the chain catching from hanging at rest and from random swings as the
rig is let go, faster than the energy law; the plan written for the runtime and read back.

The plan and the swing-up limit it is a multiple of are kept in the rtctl cache (the first
run solves them: about 7 s)."""

import math

import numpy as np
import pytest

import plants
from rtctl.design.limit import MARGIN
from rtctl.controller.swingup import load_swing_track
from rtctl.design.swingup_track import (ENERGY_LAW_WORST_CATCH_S, RATE_FILTER_S, RIG_SWING_RAD, TRAVEL_HEADROOM_M,
                                        TRAVEL_MARGIN_M, MeasuredDeviation, PlanInfeasible, TrackEvaluator,
                                        TrackSettings, add_track, check_starts, held_within, main, plan_swingup,
                                        search_tracking, track_rows, tracking_force)

FORCE, TRAVEL = 6.0, 0.42
# The search's choice (docs/swingup-limit.md, "Tracking the plan")
CHOICE = TrackSettings(time_margin=0.2, force_margin=0.0, handover_rad=0.4)
# The swing-up limit (rtctl/design/swingup_limit.py, 60 intervals, 0.42 m, 6 N): (3.312, 3.344] s
LIMIT_S = 3.344


@pytest.fixture(scope="module")
def evaluator():
    return TrackEvaluator(plants.get("cartpole"), force_limit_n=FORCE, travel_limit_m=TRAVEL)


@pytest.fixture(scope="module")
def plan(evaluator):
    p = evaluator.plan(CHOICE.time_margin, CHOICE.force_margin)
    assert p is not None
    return p


@pytest.fixture(scope="module")
def outcome(evaluator):
    return evaluator.evaluate(CHOICE)


def test_the_limit_is_the_documented_one(evaluator):
    assert evaluator.limit.feasible_s == pytest.approx(LIMIT_S, abs=1e-3)


def test_the_plan_keeps_its_tightened_bounds_from_hanging_to_upright(plan):
    assert plan.horizon_s == pytest.approx(round(1.2 * plan.min_time_s * 1000) / 1000, abs=1e-12)
    assert plan.force_bound_n == pytest.approx(FORCE)
    assert plan.travel_bound_m == pytest.approx(TRAVEL - TRAVEL_MARGIN_M)
    n = plan.steps
    assert n == round(plan.horizon_s * 1000) and plan.x_ref.shape == (n + 1, 4) and plan.K.shape == (n + 1, 4)
    assert plan.t[-1] == pytest.approx(plan.horizon_s)
    # the program keeps MARGIN inside the bounds; the 1 kHz reference integrated between its
    # interval states may bulge out a hair
    assert np.max(np.abs(plan.u_ff)) <= MARGIN * plan.force_bound_n + 1e-9
    assert np.max(np.abs(plan.x_ref[:, 0])) <= plan.travel_bound_m + 2e-3
    assert np.max(np.abs(plan.x_ref[:, 0])) > 0.8 * plan.travel_bound_m   # it uses most of the rail
    assert plan.x_ref[0] == pytest.approx([0.0, math.pi, 0.0, 0.0])
    assert plan.x_ref[-1] == pytest.approx([0.0, 0.0, 0.0, 0.0], abs=1e-6)
    assert np.ptp(plan.x_ref[:, 1]) > math.pi * 0.99
    # the 1 kHz reference is the plan: at the interval starts it is the program's states
    every = n / len(plan.u_plan)
    if every == int(every):
        assert plan.x_ref[::int(every)] == pytest.approx(plan.x_plan, abs=1e-9)
    # the last gain is the upright LQR's: a pendulum leaning to -x (theta > 0, the centre of
    # mass at x - l sin theta) is met by a force to -x, the cart run under it; the recursion
    # starts from its Riccati solution, so the plan's last gains (near upright) are close to it
    assert np.all(np.isfinite(plan.K)) and plan.K[-1, 1] > 0.0
    assert plan.K[-2] == pytest.approx(plan.K[-1], rel=0.05)
    assert plan.u_ff[-1] == 0.0


def test_the_tracking_law(plan):
    f = tracking_force(plan)
    k = plan.steps // 2
    assert f(k, plan.x_ref[k]) == pytest.approx(plan.u_ff[k])
    dx = np.array([0.01, 0.0, 0.0, 0.0])
    assert f(k, plan.x_ref[k] + dx) == pytest.approx(plan.u_ff[k] - plan.K[k] @ dx)
    # after the plan: the last row held (upright at rest, the equilibrium's force)
    assert f(plan.steps + 500, np.zeros(4)) == pytest.approx(0.0, abs=1e-9)
    assert f(plan.steps + 500, dx) == pytest.approx(-plan.K[-1] @ dx)


def test_the_loop_sees_counted_positions_and_the_plans_rates_plus_the_deviations(plan):
    seen = MeasuredDeviation(plan.x_ref, 1000.0)
    k0 = 100
    first = seen(k0, plan.x_ref[k0])
    assert first[2:] == pytest.approx(plan.x_ref[k0, 2:])  # it starts from the rates it is given
    # on the plan: the plan's rates, whatever the counts do
    for k in range(k0 + 1, k0 + 200):
        est = seen(k, plan.x_ref[k])
    assert est[2:] == pytest.approx(plan.x_ref[k, 2:], abs=0.05)
    assert abs(est[1] - plan.x_ref[k, 1]) <= math.pi / 2048 + 1e-12  # within half a count
    # a deviation growing at 0.5 rad/s: the filtered rate follows it (RATE_FILTER_S)
    for i, k in enumerate(range(k0 + 200, k0 + 400)):
        est = seen(k, plan.x_ref[k] + np.array([0.0, 0.5 * (i + 1) / 1000.0, 0.0, 0.0]))
    assert est[3] - plan.x_ref[k, 3] == pytest.approx(0.5, abs=0.05)
    # the measured law at the reference gives the feed-forward
    f = tracking_force(plan, measured=True)
    assert f(0, plan.x_ref[0]) == pytest.approx(plan.u_ff[0], abs=1e-9)


def test_the_plan_for_the_runtime_reads_back_row_for_row(outcome, tmp_path):
    import shutil

    from rtctl.controller.gains import TUNED_DIR

    target = tmp_path / "cartpole-swingup.toml"
    shutil.copy(TUNED_DIR / "cartpole-swingup.toml", target)
    limit = type("Limit", (), {"feasible_s": LIMIT_S, "infeasible_s": 3.3125})()
    rows_path = add_track(str(target), outcome, None, limit, "the test")
    track = load_swing_track(str(target))
    assert track is not None and track.file == rows_path
    assert np.array_equal(track.rows, track_rows(outcome.plan))
    assert track.handover_rad == CHOICE.handover_rad and track.rate_hz == 1000.0
    assert track.horizon_s == outcome.plan.horizon_s and track.rate_filter_ms == RATE_FILTER_S * 1e3


def test_too_short_a_horizon_has_no_plan():
    with pytest.raises(PlanInfeasible):
        plan_swingup(plants.get("cartpole"), force_limit_n=FORCE, travel_limit_m=TRAVEL, time_margin=0.0,
                     force_margin=0.1)


def _swing_error(run, plan):
    """The largest |state - reference| per component while the tracker swings."""
    n = min(plan.steps + 1, len(run.t))
    swing = run.phase[:n] == 0
    return np.max(np.abs(run.states[:n][swing] - plan.x_ref[:n][swing]), axis=0)


def test_from_hanging_at_rest_the_tracker_follows_the_plan_and_the_chain_catches(outcome, plan):
    run = outcome.runs[0]
    assert run.caught and run.handovers == 1
    err = _swing_error(run, plan)  # through the counts and the filtered deviation
    assert err[0] < 0.08 and err[1] < 0.06 and err[2] < 0.4 and err[3] < 0.4
    assert run.peak_abs_x <= TRAVEL - TRAVEL_HEADROOM_M and run.peak_abs_force <= FORCE
    # the chain takes over as the angle enters the window, before the plan's end
    assert run.caught_s < plan.horizon_s and abs(run.states[int(round(run.caught_s * 1000)), 1]) < CHOICE.handover_rad
    assert run.settled_s < 1.25 * LIMIT_S


def test_from_small_random_swings_the_tracker_pulls_in_and_the_chain_catches(outcome, plan):
    for run in outcome.runs[1:]:
        assert run.caught and run.handovers == 1
        assert run.peak_abs_x <= TRAVEL - TRAVEL_HEADROOM_M and run.peak_abs_force <= FORCE
        err = _swing_error(run, plan)
        assert err[1] < RIG_SWING_RAD + 0.05          # starts up to 0.2 rad and 0.5 rad/s off the plan
        k = int(round(run.caught_s * 1000))           # by the handover the tracker has pulled it in
        assert np.all(np.abs(run.states[k] - plan.x_ref[k]) < [0.08, 0.05, 0.15, 0.15])


def test_the_worst_catch_beats_the_energy_law(outcome):
    """The energy law (rtctl/design/swingup.py, searched) catches at 5.61 s worst over the same
    4 starts, settled about 6.5 s; the minimum time to upright at rest is (3.312, 3.344] s.
    The catch (entering the 0.4 rad window) may come before the limit: it is not yet at rest;
    the settled time (within 0.05 rad, the cart within 5 cm) is the one to hold to the limit."""
    assert outcome.caught
    assert outcome.worst_catch_s < ENERGY_LAW_WORST_CATCH_S - 1.5
    assert outcome.worst_catch_s < 1.1 * LIMIT_S and outcome.worst_settled_s < 1.25 * LIMIT_S


def test_the_command_prints_each_start_and_plots(tmp_path, capsys):
    png = tmp_path / "track.png"
    rc = main(["--time-margin", "0.2", "--force-margin", "0.0", "--handover", "0.4", "--check", "0",
               "--plot", str(png)])
    out = capsys.readouterr().out
    assert rc == 0
    for i in range(8):
        assert f"start {i}: caught" in out
    assert "worst catch" in out and "x the limit" in out and png.stat().st_size > 10_000
    with pytest.raises(SystemExit):
        main(["--time-margin", "0.03"])


def test_the_choice_also_catches_further_random_starts(evaluator):
    out = evaluator.evaluate(CHOICE, starts=check_starts())
    assert all(r.caught for r in out.runs)
    assert max(r.peak_abs_x for r in out.runs) <= TRAVEL - TRAVEL_HEADROOM_M


@pytest.mark.heavy
def test_a_small_search_picks_the_earliest_checked_catch(evaluator):
    lines: list[str] = []
    s = search_tracking(evaluator, time_margins=(0.075, 0.2), force_margins=(0.0, 0.02), handovers_rad=(0.3, 0.4),
                        check=check_starts(6), progress=lines.append, use_cache=False)
    assert s.best.caught and s.check is not None and all(held_within(r, TRAVEL) for r in s.check.runs)
    # every grid point that caught earlier was tried on the check starts and missed one
    faster = [st for st, catch, _ in s.table if math.isfinite(catch) and catch < s.best.worst_catch_s - 1e-9]
    tried = dict(s.checked)
    assert all(st in tried and tried[st] < 6 for st in faster)
    assert s.best.worst_catch_s < ENERGY_LAW_WORST_CATCH_S
    assert len(lines) >= 4
