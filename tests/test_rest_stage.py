"""The rest stage (rtctl.design.rest_stage): a quieter law behind a chain's last stage,
taking over inside a small set it is certified to hold, and not allowed to hold the cart
less tightly."""

import math
import tomllib
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

import plants
from rtctl.cli import main
from rtctl.controller.gains import ChainGains, Gains, load_controller
from rtctl.controller.kernel import load_kernel
from rtctl.controller.layout import MAX_STAGES
from rtctl.design import certificate
from rtctl.design.certificate import Grid2D
from rtctl.design.certificate_text import format_certificate
from rtctl.design.chain import chain_of
from rtctl.design.families import closed_loop_eigs
from rtctl.design.polish import _violations, bounds_of, figure_keys, judged_figures
from rtctl.design.rest_stage import (HELD, REST_SCALE, add_rest_stage, held_bounds, rest_stage_loop,
                                     step_overshoot)
from rtctl.design.progress import estimate_for
from rtctl.design.run import TuneRequest, make_plan, rest_stage_designs

SHIPPED = "rtctl/tuned/cartpole.toml"
# the chain the rest-stage searches ran behind (shipped until the rest stage was; without its certificate)
CHAIN_OF_2 = str(Path(__file__).parent / "data" / "cartpole-chain-of-2.toml")
# the rest stage a search without the bounds on holding the cart found behind that chain
# (rtctl tune cartpole --certify ... --rest-stage, 160 candidates, before those bounds)
QUIET_POLES = np.array([-5.027874799495773, -1.6731710739183716 + 2.630309229335127j,
                        -1.6731710739183716 - 2.630309229335127j, -1.611045563148676])
QUIET_RHO = 0.001387926479216155


@pytest.fixture(scope="module")
def setting():
    """The rest stage's search behind the chain of 2 (computed once: its loop measures the
    chain's own set-point step; nothing here changes it)."""
    plant = plants.get("cartpole")
    _, law = load_controller(CHAIN_OF_2, plant)
    plan = make_plan(TuneRequest(plant="cartpole"))
    digital = next(s for s in plan.scenarios if s.estimator is not None)
    loop, why = rest_stage_loop(plant, law, plan.objective.scenario, plan.input_limit, digital)
    return plant, law, plan, digital, loop, why


def at(loop, poles: np.ndarray, rho: float) -> ChainGains:
    return loop.make(np.concatenate([np.log(np.real(np.poly(poles))[1:][::-1]), [math.log(rho)]]))


def test_the_search_starts_behind_the_last_stage_at_its_poles_slowed_and_inside_its_set(setting):
    plant, law, _, _, loop, why = setting
    assert loop is not None and why == "" and loop.screen
    cand = loop.make(loop.x0)
    assert isinstance(cand, ChainGains) and len(cand.stages) == len(law.stages) + 1
    assert cand.stages[:-1] == law.stages and cand.accel_noise == law.accel_noise
    rest = cand.stages[-1]
    assert rest.gains.sat == () and rest.gains.hsat == ()  # it acts only near rest
    slowed = np.real(np.poly(closed_loop_eigs(plant, law.final) * REST_SCALE))
    assert np.allclose(np.real(np.poly(closed_loop_eigs(plant, rest.gains))), slowed, rtol=1e-6)
    assert 0 < rest.rho < law.stages[-1].rho
    assert loop.hi[-1] <= math.log(law.stages[-1].rho)  # never wider than the set it takes over in


def test_a_rest_stage_holds_its_set_and_the_stage_before_still_brings_its_own_in_or_is_refused(setting):
    """Both sets, judged as the certificate judges; a rest set far wider is refused."""
    _, _, _, _, loop, _ = setting
    assert loop.certified(at(loop, QUIET_POLES, QUIET_RHO))
    assert not loop.certified(at(loop, QUIET_POLES, 1.0))


@pytest.mark.heavy
def test_a_quieter_rest_stage_that_leaves_the_cart_off_centre_at_10_s_is_outside_its_bounds(setting):
    """The rest stage found without the bounds on holding the cart: 17% quieter at rest, no
    slower to settle, and its cart wanders less at rest (3.7 mm against 5.9), but it recentres
    slower: at 10 s after the book's condition the cart is centred 1.35 mm off (the median of
    15 probes), over the constraint's 1 mm (0.7 mm without it). The bound is on where the cart
    is centred, not where it is at 10 s: that is a sample of the limit cycle (1.9 mm from the
    book's condition alone, 0.95 mm where the gains differ from these by rounding)."""
    plant, law, plan, digital, loop, _ = setting
    quiet = at(loop, QUIET_POLES, QUIET_RHO)
    keys = figure_keys(plant)
    assert keys["final_offset"] == "x_centre_at_10_s"
    before = judged_figures(plant, "backstepping", law, digital, plan.input_limit)
    after = judged_figures(plant, "backstepping", quiet, digital, plan.input_limit)
    assert after["rms_input_at_rest"] < 0.85 * before["rms_input_at_rest"]
    bounds = bounds_of(before, 2.011, plan.objective.constraints, keys["final_offset"])
    assert bounds["final_offset"] == plan.objective.constraints.final_offset > before["x_centre_at_10_s"]
    held = held_bounds(plant, before, digital)
    assert set(held) == set(HELD) and held["wander_at_rest"] >= 1.05 * before[keys["wander_at_rest"]]
    assert set(_violations(after, {**bounds, **held}, keys)) == {"final_offset"}
    assert after["x_centre_at_10_s"] > 1.2 * plan.objective.constraints.final_offset


def test_a_rest_stage_that_lets_a_set_point_step_overshoot_more_is_refused_with_the_figures(setting):
    """The chain's last stage's poles at 0.7x, behind it at its own level: quieter at rest, but
    a 0.1 m step of the cart's set point overshoots by 9.7 mm against 5.8 without it."""
    plant, law, plan, digital, loop, _ = setting
    assert loop.refused(at(loop, QUIET_POLES, QUIET_RHO)) is None
    slow = at(loop, closed_loop_eigs(plant, law.final) * 0.7, law.stages[-1].rho)
    assert step_overshoot(plant, slow, digital, plan.input_limit) > step_overshoot(plant, law, digital,
                                                                                   plan.input_limit) + 0.002
    why = loop.refused(slow)
    assert why is not None and why.startswith("a 0.1 step of the set point overshoots by")


# The search's default-set run measures the RMS input at rest (and the wander there) over 20 s
# runs (certificate.REST_S is 60: the 32 rest runs of each candidate were most of the search's
# time) and the 2-D region on a 9 x 9 grid of the same span (the certificate's is 25 x 25):
# the same judging, cheaper figures; it keeps a rest stage as the full run does (one candidate
# within every bound). The @slow run is the search as `rtctl tune --rest-stage` runs it.
SHORT_REST_S = 20.0


@pytest.mark.heavy
@pytest.mark.parametrize("short", [True, pytest.param(False, marks=pytest.mark.slow)], ids=["short", "full"])
def test_the_search_end_to_end_keeps_only_a_candidate_within_all_its_bounds(setting, short, monkeypatch):
    """A short search (12 candidates) behind the shipped chain: whatever it returns is within
    the polish's bounds and the bounds on holding the cart, or the chain as it was, with why."""
    plant, law, plan, digital, _, _ = setting
    grid = plan.grid
    if short:
        monkeypatch.setattr(certificate, "REST_S", SHORT_REST_S)
        grid = Grid2D(grid.index, np.linspace(grid.q_values[0], grid.q_values[-1], 9),
                      np.linspace(grid.p_values[0], grid.p_values[-1], 9))
    out, note = add_rest_stage(plant, law, digital, plan.objective.scenario, plan.input_limit, grid,
                               constraints=plan.objective.constraints, settle_max=2.011, budget=12, seed=0)
    assert note["evaluations"] == 12 and set(HELD) <= set(note["bounds"])
    # what turned candidates away, by bound (or the screen: the sets or the step)
    assert all(k in note["bounds"] or k == "screen" for k in note["outside"])
    assert sum(note["outside"].values()) >= 1
    if note["kept"]:
        perf = judged_figures(plant, "backstepping", out, digital, plan.input_limit)
        assert len(out.stages) == len(law.stages) + 1
        assert _violations(perf, note["bounds"], figure_keys(plant)) == {}
        assert perf["rms_input_at_rest"] < note["before"]["rms_input_at_rest"]
    else:
        assert out is law and note["why"]


def test_a_full_chain_and_a_law_with_integral_action_get_no_rest_stage_and_say_why(setting):
    plant, law, plan, digital, _, _ = setting
    kernel = load_kernel(plant)
    stages = [(s.gains, s.rho, np.asarray(s.P)) for s in law.stages]
    while len(stages) < MAX_STAGES:
        stages.append(stages[-1])
    full = replace(chain_of(kernel, stages), accel_noise=law.accel_noise)
    out, note = add_rest_stage(plant, full, digital, plan.objective.scenario, plan.input_limit, plan.grid,
                               constraints=plan.objective.constraints, settle_max=None, budget=12, seed=0)
    assert out is full and not note["kept"] and "as many as the kernel holds" in note["why"]
    integral = replace(law.final, lam=1.0, accel_noise=law.accel_noise)
    out, note = add_rest_stage(plant, integral, digital, plan.objective.scenario, plan.input_limit, plan.grid,
                               constraints=plan.objective.constraints, settle_max=None, budget=12, seed=0)
    assert out is integral and not note["kept"] and "integral action" in note["why"]


def test_the_rest_stage_and_its_budget_are_refused_where_they_do_not_apply(capsys):
    assert main(["tune", "cartpole", "--polish-budget", "100", "--no-limit"]) == 2
    assert "--polish-budget is the budget of --polish and --rest-stage" in capsys.readouterr().err
    assert main(["tune", "cartpole", "--rest-stage", "--polish-budget", "5", "--no-limit"]) == 2
    assert "--polish-budget must be at least 12" in capsys.readouterr().err


def test_the_estimate_counts_the_rest_stage_for_each_design():
    base = estimate_for(TuneRequest(plant="cartpole"))(1.0)
    rest = estimate_for(TuneRequest(plant="cartpole", rest_stage=True))(1.0)
    lqr = estimate_for(TuneRequest(plant="cartpole", lqr=True))(1.0)
    lqr_rest = estimate_for(TuneRequest(plant="cartpole", lqr=True, rest_stage=True))(1.0)
    assert rest > base and lqr_rest > lqr
    assert estimate_for(TuneRequest(plant="cartpole", rest_stage=True, rest_budget=320))(1.0) > rest
    assert rest - base == pytest.approx(2 * (lqr_rest - lqr))  # the law's and the peer's, alike


def test_a_design_without_a_filter_of_its_own_is_left_as_it_is_with_why():
    """The book's gains carry no Kalman filter: no RMS input at rest of their own to lower."""
    plant = plants.get("cartpole")
    plan = make_plan(TuneRequest(plant="cartpole", limit=False))
    book = Gains.book(plant)
    (_, _, got, note), = rest_stage_designs(plan, TuneRequest(plant="cartpole", rest_stage=True),
                                            [("law", "backstepping", book, {})])
    assert got is book and not note["rest_stage"]["kept"] and "filter" in note["rest_stage"]["why"]


def test_the_summary_says_what_the_rest_stage_search_found_or_why_not():
    cert = tomllib.loads(Path(SHIPPED).read_text())["certificate"]
    cert["search"]["rest_stage"] = {
        "kept": True, "evaluations": 160, "seconds": 123.0,
        "before": {"rms_input_at_rest": 0.0747, "settle_s": 1.78},
        "after": {"rms_input_at_rest": 0.0616, "settle_s": 1.9, "stages": 3, "rho": 0.00139},
        "wander_at_rest": {"before": 0.00598, "after": 0.00473},
        "final_offset": {"before": 0.00072, "after": 0.00081},
        "step_overshoot": {"before": 0.0058, "after": 0.00505}}
    lines = [ln for ln in format_certificate(cert).splitlines() if ln.strip().startswith("rest stage")]
    assert "0.0747 -> 0.0616" in lines[0] and "stage 3 takes over inside V <= 0.00139" in lines[0]
    assert "wander at rest 0.00598 -> 0.00473" in lines[1] and "centred at 10 s about the book's condition " \
        "0.00072 -> 0.00081" in lines[1]
    assert "overshoots 0.0058 -> 0.00505" in lines[1]
    cert["search"]["rest_stage"] = {"kept": False, "why": "no design within the bounds was quieter",
                                    "evaluations": 160, "outside": {"settle_s": 40, "final_offset": 90, "screen": 7}}
    assert ("rest stage     not kept: no design within the bounds was quieter (of 160 candidates, outside: "
            "final_offset 90, settle_s 40, sets or step 7)") in format_certificate(cert)


@pytest.mark.heavy
def test_the_shipped_law_ends_with_a_rest_stage_quieter_and_within_every_bound():
    """The shipped cart-pole law is its chain with a rest stage behind (`rtctl tune cartpole
    --certify ... --polish --rest-stage`): against the same chain without it, quieter at rest by
    a fifth, within the polish's bounds and the bounds on holding the cart, its set held and a
    step of the set point overshooting no more."""
    plant = plants.get("cartpole")
    _, law = load_controller(SHIPPED, plant)
    plan = make_plan(TuneRequest(plant="cartpole"))
    digital = next(s for s in plan.scenarios if s.estimator is not None)
    chain = replace(law, stages=law.stages[:-1])
    loop, why = rest_stage_loop(plant, chain, plan.objective.scenario, plan.input_limit, digital)
    assert why == "" and loop.certified(law) and loop.refused(law) is None
    keys = figure_keys(plant)
    before = judged_figures(plant, "backstepping", chain, digital, plan.input_limit)
    after = judged_figures(plant, "backstepping", law, digital, plan.input_limit)
    assert after["rms_input_at_rest"] < 0.85 * before["rms_input_at_rest"]
    bounds = {**bounds_of(before, 2.011, plan.objective.constraints, keys["final_offset"]),
              **held_bounds(plant, before, digital)}
    assert _violations(after, bounds, keys) == {}
