"""The polish for the rest (rtctl.design.polish), the law's coupling gamma that lets the law
place any linear loop, and the RMS input at rest measured over many starts."""


from pathlib import Path

import numpy as np
import pytest

import plants
from rtctl.controller.gains import Gains, GainsError, load_controller, write_controller_file
from rtctl.controller.kernel import load_kernel
from rtctl.controller.linear import linearise
from rtctl.design import certificate
from rtctl.design.certificate import FLOOR_COUNTS, Grid2D, rest_starts
from rtctl.design.chain import law_jacobian
from rtctl.design.families import LawFamily, _split_poles
from rtctl.design.polish import (ackermann, coupled_error_gains, judged_figures, law_with_poles, lqr_loop,
                                 polish, region_share)
from rtctl.design.run import TuneRequest, make_plan
from rtctl.sim.region import digital_scenario, exact_scenario

SHIPPED_PEER = "rtctl/tuned/cartpole-lqr.toml"
# the law's chain of 2 (shipped until its rest stage was): its last stage saturates the cart's error
CHAIN_OF_2 = str(Path(__file__).parent / "data" / "cartpole-chain-of-2.toml")
# The searches' tests measure the RMS input at rest over 20 s runs (REST_S is 60: each candidate's
# 32 rest runs were most of a polish's time) and the 2-D region on a 9 x 9 grid of the same span
# (25 x 25 in the certificate): the same judging, cheaper figures. The @slow variants run them as
# `rtctl tune --polish` does.
SHORT_REST_S = 20.0


def coarse(grid: Grid2D, points: int = 9) -> Grid2D:
    """``grid``'s span on ``points`` x ``points``."""
    return Grid2D(grid.index, np.linspace(grid.q_values[0], grid.q_values[-1], points),
                  np.linspace(grid.p_values[0], grid.p_values[-1], points))


@pytest.fixture
def short_rest(monkeypatch):
    """The rest runs of every performance figure SHORT_REST_S long (certificate.REST_S)."""
    monkeypatch.setattr(certificate, "REST_S", SHORT_REST_S)


@pytest.mark.parametrize("pair", [(-5.2 + 3.9j, -5.2 - 3.9j), (-0.3 + 2.0j, -0.3 - 2.0j), (-0.5, -1.0),
                                  (-2.0, -8.0), (-1.0 + 0.5j, -1.0 - 0.5j)])
def test_the_coupling_places_any_stable_pair_on_z1_z2(pair):
    c1, c2, gamma = coupled_error_gains(np.array(pair))
    assert c1 > 0 and c2 > 0 and gamma > 0
    placed = np.sort_complex(np.roots([1.0, c1 + c2, gamma + c1 * c2]))
    assert np.allclose(placed, np.sort_complex(np.array(pair)), atol=1e-9)


def test_the_book_coupling_is_kept_where_it_can_place_the_pair():
    c1, c2, gamma = coupled_error_gains(np.array([-2.0, -8.0]))  # product 16 > 1, real: the book can
    assert gamma == 1.0


def test_the_law_reproduces_an_lqr_loop_only_with_the_coupling():
    """The cart-pole peer shipped before 2026-12-20 had the poles -5.23 +- 3.92j, -1.74 +- 1.24j:
    no realisation in the book's law (gamma = 1: the (z1, z2) pair's imaginary part is at
    most 1); with gamma free the law's linearisation is that loop's gain to 1e-6."""
    plant = plants.get("cartpole")
    _, law = load_controller(CHAIN_OF_2, plant)
    lin = linearise(plant)
    poles = np.array([-5.23 + 3.92j, -5.23 - 3.92j, -1.74 + 1.24j, -1.74 - 1.24j])
    K = ackermann(lin.A, lin.B, np.real(np.poly(poles))[1:][::-1])
    assert _split_poles(poles) is None  # the book's law cannot
    twin = law_with_poles(LawFamily(plant, law.final, digital=False, poles=True), law.final, poles)
    assert twin is not None and twin.gamma != 1.0
    Kx, _ = law_jacobian(load_kernel(plant), twin)
    assert np.allclose(Kx, -K, rtol=1e-6)


def test_ackermann_places_the_closed_loop_polynomial():
    plant = plants.get("cartpole")
    lin = linearise(plant)
    target = np.array([-1.0 + 1.0j, -1.0 - 1.0j, -3.0, -6.0])
    K = ackermann(lin.A, lin.B, np.real(np.poly(target))[1:][::-1])
    assert np.allclose(np.sort_complex(np.linalg.eigvals(lin.A - lin.B @ K)), np.sort_complex(target), atol=1e-8)


def test_gamma_round_trips_through_a_controller_file_and_bad_values_are_refused(tmp_path):
    plant = plants.get("cartpole")
    g = Gains(K1=((2.9,),), K2=((0.59,),), c1=5.2, c2=5.2, lam=0.0, gamma=15.4)
    write_controller_file(tmp_path / "a.toml", plant, "backstepping", g)
    assert "gamma = 15.4" in (tmp_path / "a.toml").read_text()
    assert load_controller(str(tmp_path / "a.toml"), plant)[1].gamma == 15.4
    book = Gains(K1=((2.9,),), K2=((0.59,),), c1=5.2, c2=5.2, lam=0.0)
    write_controller_file(tmp_path / "b.toml", plant, "backstepping", book)
    assert "gamma" not in (tmp_path / "b.toml").read_text()  # the book's law: files stay as they were
    (tmp_path / "c.toml").write_text('[controller]\nkind = "backstepping"\nplant = "cartpole"\n[gains]\n'
                                     'K = [[1.0]]\nc1 = 1.0\nc2 = 1.0\nlambda = 0.0\ngamma = -2.0\n')
    with pytest.raises(GainsError, match="gamma must be a finite number > 0"):
        load_controller(str(tmp_path / "c.toml"), plant)


def test_rest_starts_lie_within_the_floor_counts_and_do_not_change_between_calls():
    plant = plants.get("cartpole")
    sc = digital_scenario(plant)
    a, b = rest_starts(plant, sc), rest_starts(plant, sc)
    assert np.array_equal(a, b) and len(a) >= 16
    res = np.asarray(sc.estimator.resolution)
    assert np.all(np.abs(a[:, :plant.n]) <= FLOOR_COUNTS * res + 1e-15)
    assert np.all(a[:, plant.n:] == 0.0)
    assert len({tuple(r) for r in a}) == len(a)  # distinct starts, not one repeated
    assert np.array_equal(rest_starts(plant, exact_scenario(plant)), np.zeros((1, 2 * plant.n)))


@pytest.mark.heavy
@pytest.mark.parametrize("short", [True, pytest.param(False, marks=pytest.mark.slow)], ids=["short", "full"])
def test_the_polish_returns_a_quieter_design_no_worse_on_settling_and_region_or_the_design_itself(
        short, monkeypatch):
    if short:
        monkeypatch.setattr(certificate, "REST_S", SHORT_REST_S)
    plant = plants.get("cartpole")
    plan = make_plan(TuneRequest(plant="cartpole"))
    grid = coarse(plan.grid) if short else plan.grid
    digital = next(s for s in plan.scenarios if s.estimator is not None)
    _, lqr = load_controller(SHIPPED_PEER, plant)
    before = judged_figures(plant, "lqr", lqr, digital, plan.input_limit)
    got, note = polish(plant, lqr_loop(plant, lqr), lqr, digital, plan.input_limit, grid,
                       constraints=plan.objective.constraints, budget=12, seed=0)
    assert note["evaluations"] == 12
    assert note["before"]["rms_input_at_rest"] == before["rms_input_at_rest"]  # judged as the test judges
    if note["kept"]:
        after = judged_figures(plant, "lqr", got, digital, plan.input_limit)
        assert after["rms_input_at_rest"] < before["rms_input_at_rest"]
        assert after["settle_s"] <= before["settle_s"]
        assert after["rms_input_at_rest"] == pytest.approx(note["after"]["rms_input_at_rest"])
        assert region_share(plant, "lqr", got, digital, plan.input_limit, grid) >= \
            region_share(plant, "lqr", lqr, digital, plan.input_limit, grid)
    else:
        assert got is lqr and note["why"]


def test_polish_leaves_plants_with_more_than_one_actuated_coordinate_and_filterless_designs_as_they_are():
    from rtctl.design.run import polish_designs

    vtol = make_plan(TuneRequest(plant="vtol"))
    book = Gains.book(plants.get("vtol"))
    (label, kind, got, note), = polish_designs(vtol, TuneRequest(plant="vtol", polish=True),
                                               [("law", "backstepping", book, {"method": "m"})])
    assert got is book and note["method"] == "m"
    assert not note["polish"]["kept"] and "more than one actuated" in note["polish"]["why"]
    cart = make_plan(TuneRequest(plant="cartpole"))
    book = Gains.book(plants.get("cartpole"))  # no filter of its own
    (_, _, got, note), = polish_designs(cart, TuneRequest(plant="cartpole", polish=True),
                                        [("law", "backstepping", book, {})])
    assert got is book and "without a filter" in note["polish"]["why"]


def test_the_bounds_are_the_constraints_widened_to_what_the_design_already_has():
    """A chain kept for its reach settled in 2.69 s against the region search's 2.5 s
    constraint: bounded by the constraint, no candidate near it could be kept, the design
    itself not either."""
    from rtctl.design.polish import _violations, bounds_of, figure_keys
    from rtctl.design.evaluate import Constraints

    keys = figure_keys(plants.get("cartpole"))
    con = Constraints(settle_s=2.5, rms_input=0.25, slowest_pole=-0.5, final_offset=1e-3)
    before = {"settle_s": 2.69, "rms_input_at_rest": 0.08, "x_centre_at_10_s": 2e-3, "slowest_pole": -2.3}
    b = bounds_of(before, 2.69, con, keys["final_offset"])
    assert b == {"settle_s": 2.69, "rms_input": 0.25, "final_offset": 2e-3, "slowest_pole": -0.5}
    assert _violations({**before, "rms_input_at_rest": 0.07}, b, keys) == {}
    assert set(_violations({**before, "settle_s": 2.8, "slowest_pole": -0.4}, b, keys)) == \
        {"settle_s", "slowest_pole"}
    # a bound on a figure the candidate lacks is a violation, not a pass
    assert set(_violations(before, {**b, "wander_at_rest": 0.01}, keys)) == {"wander_at_rest"}
    assert bounds_of({**before, "settle_s": 1.8}, None, con, keys["final_offset"])["settle_s"] == 2.5
    # the offset bound is on where the cart is centred at 10 s, not where it is then (a sample of its cycle)
    assert set(_violations({**before, "x_offset_at_10_s": 5e-3}, b, keys)) == set()
    assert set(_violations({**before, "x_centre_at_10_s": 3e-3}, b, keys)) == {"final_offset"}


@pytest.mark.heavy
def test_a_design_at_the_other_s_loop_has_that_loop_and_is_judged_as_its_own_candidates(short_rest):
    """The polish's coordinates are the same for both kinds: the law moved to the peer's
    loop coordinates has the peer's linear gain (and filter), and try_loop refuses it with
    the reason when it is outside the bounds or not quieter."""
    from rtctl.design.polish import law_loop, try_loop
    from rtctl.sim.region import snap_accel

    plant = plants.get("cartpole")
    plan = make_plan(TuneRequest(plant="cartpole"))
    digital = next(s for s in plan.scenarios if s.estimator is not None)
    _, law = load_controller(CHAIN_OF_2, plant)
    _, lqr = load_controller(SHIPPED_PEER, plant)
    loop = law_loop(plant, law, plan.objective.scenario, plan.input_limit)
    x = lqr_loop(plant, lqr).x0
    moved = loop.make(x)
    Kx, _ = law_jacobian(load_kernel(plant), moved.final)
    assert np.allclose(Kx, -np.asarray(lqr.K), rtol=1e-6)
    assert moved.accel_noise == snap_accel(lqr.accel_noise)
    assert moved.stages[0] == law.stages[0]  # the front is the chain's own
    cand, found = try_loop(plant, loop, law, x, digital, plan.input_limit, plan.grid,
                           bounds={"settle_s": 0.5}, rms_to_beat=1.0)
    assert cand is None and "settle_s" in found["why"]
    cand, found = try_loop(plant, loop, law, x, digital, plan.input_limit, plan.grid,
                           bounds={}, rms_to_beat=0.0)
    assert cand is None and found["why"] == "not quieter" and found["rms_input_at_rest"] > 0


@pytest.mark.heavy
def test_each_design_tries_the_loop_the_other_s_polish_found(monkeypatch, short_rest):
    """Whatever loop either design has or its polish finds, both get: here the peer's search
    'finds' its own loop (a stand-in for the search), and the law, left as it was by its own,
    is offered that loop and judged on it; the peer is offered the law's loop as it was."""
    from dataclasses import replace

    from rtctl.design import polish as polish_module
    from rtctl.design.run import polish_designs

    plant = plants.get("cartpole")
    plan = make_plan(TuneRequest(plant="cartpole"))
    plan = replace(plan, grid=coarse(plan.grid))
    _, law = load_controller(CHAIN_OF_2, plant)
    _, lqr = load_controller(SHIPPED_PEER, plant)
    calls, held = [], {}

    def fake_polish(plant, loop, design, scored, input_limit, grid, *, constraints, settle_max=None, label="",
                    before=None, **kw):
        calls.append(label)
        held[label] = (kw["extra_bounds"]["wander_at_rest"], before["x_wander_at_rest"])
        note = {"before": {"rms_input_at_rest": 0.09, "settle_s": 1.95}, "bounds": {"settle_s": 1.96},
                "evaluations": 0, "seconds": 0.0}
        if label == "LQR":
            return design, {**note, "kept": True, "after": {"rms_input_at_rest": 0.085, "settle_s": 1.95,
                                                            "accel_noise": design.accel_noise}}
        return design, {**note, "kept": False, "why": "no design within the bounds was quieter"}

    monkeypatch.setattr(polish_module, "polish", fake_polish)
    out = polish_designs(plan, TuneRequest(plant="cartpole", polish=True),
                         [("law", "backstepping", law, {}), ("LQR", "lqr", lqr, {})])
    assert calls == ["law", "LQR"]
    from rtctl.design.rest_stage import WANDER_MARGIN, one_count

    count = one_count(plant, next(sc for sc in plan.scenarios if sc.estimator is not None))
    assert set(held) == {"law", "LQR"}
    for bound, wander in held.values():  # each holds the cart as tightly at rest, as a rest stage must
        assert bound == pytest.approx(max(wander * (1 + WANDER_MARGIN), wander + count))
    (_, _, got_law, law_note), (_, _, got_lqr, lqr_note) = out
    other = law_note["polish"]["other_loop"]
    assert other["from"] == "LQR" and "rms_input_at_rest" in other
    # the chain of 2's last stage saturates the cart's error: offered with it and without it
    assert [a["saturated"] for a in other["attempts"]] == [True, False]
    assert lqr_note["polish"]["other_loop"]["from"] == "law"  # its loop as it was: offered too
    if other["kept"]:
        Kx, _ = law_jacobian(load_kernel(plant), got_law.final)
        assert np.allclose(Kx, -np.asarray(lqr.K), rtol=1e-6) and law_note["polish"]["kept"]
        assert law_note["polish"]["after"]["rms_input_at_rest"] == other["rms_input_at_rest"] < 0.09
    else:
        assert got_law is law and other["why"]


def test_a_stage_holds_its_set_as_the_certificate_judges_convergence():
    """The shipped peer's loop in the law's last stage, linear, settles into a limit cycle of
    6 mm in x: more than half of the fixed 0.01 m tolerance, less than the certificate's
    twice-the-floor. Held to the fixed tolerance it failed from every sample of the set the
    front hands over; judged as the certificate judges, it holds that set."""
    from rtctl.design.polish import law_loop
    from rtctl.sim.region import judged_scenario, scenario_for

    plant = plants.get("cartpole")
    plan = make_plan(TuneRequest(plant="cartpole"))
    _, law = load_controller(CHAIN_OF_2, plant)
    _, lqr = load_controller(SHIPPED_PEER, plant)
    loop = law_loop(plant, law, plan.objective.scenario, plan.input_limit, saturated=False)
    cand = loop.make(lqr_loop(plant, lqr).x0)
    kernel = load_kernel(plant)
    buf = kernel.new_buffer(cand.final, input_limit=plan.input_limit)
    judged, floor = judged_scenario(kernel, buf, scenario_for(plant, plan.objective.scenario, cand.accel_noise))
    assert floor is not None and 2 * floor[0] > 0.01 and judged.tol[0] > 0.01  # the widened x tolerance
    assert loop.certified(cand)
