"""Gain design: structure checks, the search, the LQR peer, controller files, the CLI."""

import json
import math

import numpy as np
import pytest

import plants
from rtctl.cli import main
from rtctl.controller.linear import linearise, zero_dynamics_eigs
from rtctl.controller.lqr import design_lqr
from rtctl.sim.region import exact_scenario, psi_margin
from rtctl.controller.structure import analyse_structure
from rtctl.design.evaluate import Objective, TuneConfig, book_direction
from rtctl.design.tune import tune, tune_lqr
from rtctl.controller.gains import Gains, GainsError, load_controller, write_controller_file
from rtctl.controller.kernel import load_kernel
from rtctl.controller.layout import STATUS_OK


@pytest.mark.heavy
def test_brockett_flags_exactly_the_usv_and_the_manipulator():
    failing = {name for name in plants.NAMES if not analyse_structure(plants.get(name)).brockett_ok}
    assert failing == {"usv", "manipulator"}


def small_config(plant, seed, budget=24):
    objective = Objective(kind="book", scenario=exact_scenario(plant, 4.0), probe=book_direction(plant),
                          direction=book_direction(plant), scale_hi=3.0)
    return TuneConfig(objective=objective, input_limit=plant.input_limit, seed=seed, budget=budget)


@pytest.mark.heavy
def test_tuning_is_reproducible_for_a_seed_and_never_worse_than_its_start():
    plant = plants.get("cartpole")
    a = tune(plant, small_config(plant, 3, budget=12))
    b = tune(plant, small_config(plant, 3, budget=12))
    assert a.gains == b.gains and a.score == b.score
    assert a.evaluation.value <= a.start_evaluation.value  # the start is in the population
    z = zero_dynamics_eigs(plant, np.array(a.gains.K1), np.array(a.gains.K2))
    assert np.max(z.real) < 0


def test_the_budget_is_honoured_or_refused_with_the_minimum(capsys):
    """Issue 14: a budget below 80 was silently raised to 80."""
    plant = plants.get("cartpole")
    r = tune(plant, small_config(plant, 0, budget=20))
    assert r.evaluations <= 20 and r.evaluations >= 20 - r.population
    with pytest.raises(ValueError, match="at least 12"):
        tune(plant, small_config(plant, 0, budget=5))
    assert main(["tune", "cartpole", "--budget", "5", "--no-limit"]) == 2
    assert "--budget must be at least 12" in capsys.readouterr().err


def test_the_lqr_peer_is_searched_on_the_same_objective_and_budget():
    plant = plants.get("cartpole")
    config = small_config(plant, 1, budget=12)
    peer, law = tune_lqr(plant, config), tune(plant, config)
    assert peer.evaluations == law.evaluations <= 12
    assert peer.gains.Q and peer.gains.source.startswith("discrete LQR")  # its diagonal weights are searched
    assert peer.evaluation.value <= peer.start_evaluation.value


@pytest.mark.heavy
def test_progress_shows_from_the_first_evaluation_and_for_each_phase(cheap_certificates):
    """Issue 14: the bar first appeared at 25 s of 30 s, and nothing showed during the certificate."""
    import io

    from rtctl.design.progress import ProgressPrinter, estimate_for
    from rtctl.design.run import TuneRequest, run_tune
    from rtctl.design.tune import CHUNK

    events = []
    request = TuneRequest(plant="cartpole", budget=16, duration_s=2.0, limit=False)
    run_tune(request, progress=lambda *e: events.append(e))
    phases = [e[0] for e in events]
    for phase in ("search (LQR)", "search (law)", "certificate (LQR)", "certificate (law)"):
        assert phase in phases
        mine = [e for e in events if e[0] == phase]
        assert mine[0][1] <= CHUNK and mine[-1][1] == mine[-1][2]  # from the first step to the last
        assert len(mine) >= 2
    stream = io.StringIO()
    printer = ProgressPrinter(stream, tty=False, estimate=estimate_for(request))
    for e in events:
        printer(*e)
    text = stream.getvalue()
    assert "estimated" in text and "s in all" in text
    assert text.index("estimated") < text.index("search (law)")


def test_the_estimate_is_measured_from_the_search_s_pace_not_from_its_first_report(monkeypatch):
    """A phase's first report arrives after its first batch: timed from it alone the pace was 0
    and the estimate the time so far (it printed 'estimated 2 s in all' for a 305 s run)."""
    import io

    from rtctl.design import progress as progress_module
    from rtctl.design.progress import ProgressPrinter, estimate_for
    from rtctl.design.run import TuneRequest

    clock = [0.0]
    monkeypatch.setattr(progress_module.time, "perf_counter", lambda: clock[0])
    request = TuneRequest(plant="cartpole", budget=320)
    stream = io.StringIO()
    printer = ProgressPrinter(stream, tty=False, estimate=estimate_for(request))  # t0 = 0
    clock[0] = 1.0
    printer("limit", 3, 3, "done")                 # a cached limit
    clock[0] = 1.8
    printer("search (LQR)", 8, 320, "best 0.4")    # the search's first report
    assert "estimated" not in stream.getvalue() and "per step" not in stream.getvalue()
    clock[0] = 9.0
    printer("search (LQR)", 16, 320, "best 0.45")  # 8 more steps in 7.2 s: 0.9 s per step
    expected = 9.0 + estimate_for(request)(0.9)
    assert f"estimated {expected:.0f} s in all" in stream.getvalue()


def test_the_estimate_counts_what_reach_and_polish_add():
    """`rtctl tune cartpole --reach` estimated 47 s and took 99 s: the axis law's search and the
    chain's stage in front (each as long as the law's) were not counted."""
    from dataclasses import replace

    from rtctl.design.progress import estimate_for
    from rtctl.design.run import TuneRequest

    plain = TuneRequest(plant="cartpole", budget=320)
    base = estimate_for(plain)(1.0)
    assert estimate_for(replace(plain, reach=True))(1.0) >= base + 2 * plain.budget
    assert estimate_for(replace(plain, polish=True))(1.0) > base + 2 * plain.polish_budget  # two designs
    assert estimate_for(replace(plain, lqr=True))(1.0) < base  # one search, one certificate


def test_help_shows_the_defaults():
    from rtctl.cli import build_parser

    text = build_parser()._subparsers._group_actions[0].choices["tune"].format_help()
    assert "default: 320" in text and "default: 0" in text


def test_lqr_kernel_is_the_linear_feedback_and_stabilises_the_linearisation():
    plant = plants.get("cartpole")
    gains = design_lqr(plant)
    lin = linearise(plant)
    assert np.max(np.linalg.eigvals(lin.A - lin.B @ np.array(gains.K)).real) < 0
    kernel = load_kernel(plant, kind="lqr")
    buf = kernel.new_buffer(gains, ref=(0.1,))
    x = np.array([0.05, 0.01, -0.02, 0.03])
    status, out = kernel.evaluate(buf, x)
    assert status == STATUS_OK
    expected = lin.tau_eq - np.array(gains.K) @ (x - np.array([0.1, 0, 0, 0]))
    assert np.allclose(out[kernel.layout.slice("tau_raw")], expected, rtol=1e-12)


def test_no_lqr_for_an_uncontrollable_linearisation():
    with pytest.raises(ValueError, match="not stabilisable|does not stabilise"):
        design_lqr(plants.get("usv"))


def test_psi_vanishes_at_a_bounded_angle_for_the_cartpole():
    """The book's 'global' claim is false: psi = 0 within |theta| < pi/2 for the book's gains."""
    plant = plants.get("cartpole")
    kernel = load_kernel(plant)
    buf = kernel.new_buffer(Gains.book(plant))
    margin = psi_margin(kernel, buf, np.array([0.5, np.pi / 2, 3.0, 3.0]), rays=64, samples=100)
    assert margin["axis_margin"] is not None and margin["axis_margin"] < np.pi / 2
    assert 0.0 < margin["margin"] < 1.0


def test_controller_files_round_trip(tmp_path):
    plant = plants.get("cartpole")
    g = Gains(K1=((2.0,),), K2=((0.5,),), c1=3.0, c2=4.0, lam=0.1)
    write_controller_file(tmp_path / "a.toml", plant, "backstepping", g, {"closed_loop_eigs": [complex(-1, 2)]})
    kind, back = load_controller(str(tmp_path / "a.toml"), plant)
    assert kind == "backstepping" and (back.K1, back.K2, back.c1, back.c2, back.lam) == (g.K1, g.K2, 3.0, 4.0, 0.1)
    lqr = design_lqr(plant)
    write_controller_file(tmp_path / "b.toml", plant, "lqr", lqr)
    kind, back = load_controller(str(tmp_path / "b.toml"), plant)
    assert kind == "lqr" and np.allclose(back.K, lqr.K)
    with pytest.raises(GainsError, match="controller.plant"):
        load_controller(str(tmp_path / "b.toml"), plants.get("crane"))
    (tmp_path / "c.toml").write_text('[controller]\nkind = "pid"\n')
    with pytest.raises(GainsError, match="controller.kind"):
        load_controller(str(tmp_path / "c.toml"), plant)


@pytest.mark.heavy
def test_tune_cli_json_has_the_certificate_fields(tmp_path, capsys, cheap_certificates):
    out = tmp_path / "g.toml"
    peer = tmp_path / "p.toml"
    assert main(["tune", "cartpole", "--budget", "16", "--duration", "3", "--seed", "2", "--out", str(out),
                 "--peer-out", str(peer), "--no-limit", "--json"]) == 0
    cert = json.loads(capsys.readouterr().out)
    for key in ("plant", "controllable", "brockett_ok", "zero_dynamics_eigs", "closed_loop_eigs",
                "psi_margin", "roa_estimate", "gains"):
        assert key in cert
    assert cert["controllable"] and cert["brockett_ok"]
    assert cert["roa_estimate"]["exact"]["book_ic_scale"] > 0
    assert {r["figure"] for r in cert["comparison"]} >= {"2-D region share (digital)", "RMS input at rest (digital)"}
    assert 0 <= cert["regions_2d"]["digital"]["share"] <= 1
    # the command is recorded, and the run is set beside the shipped pair (ahead of it nowhere at this budget)
    command = f"rtctl tune cartpole --budget 16 --duration 3 --seed 2 --out {out} --peer-out {peer} --no-limit --json"
    assert cert["search"]["commands"] == [command]
    law = cert["beside_shipped"]["law"]
    assert law["file"] == "rtctl/tuned/cartpole.toml" and law["shipped_ahead_on"] and law["commands"][0].startswith(
        "rtctl tune cartpole --reach")
    assert cert["beside_shipped"]["LQR"]["file"] == "rtctl/tuned/cartpole-lqr.toml"
    # 1 s is too short to settle in: rtctl sim exits 1 then (not converged), 2 if it could not use the file
    assert main(["sim", "cartpole", "--gains", str(out), "--duration", "1", "--json"]) in (0, 1)
    assert json.loads(capsys.readouterr().out)["gains"]["source"] == str(out)
    assert load_controller(str(peer), plants.get("cartpole"))[0] == "lqr"


@pytest.mark.heavy
def test_tune_says_why_for_a_brockett_failing_plant(capsys, cheap_certificates):
    assert main(["tune", "usv", "--duration", "2", "--json"]) == 0
    cert = json.loads(capsys.readouterr().out)
    assert cert["brockett_ok"] is False and "no smooth static feedback" in cert["verdict"]
    assert main(["tune", "usv", "--lqr"]) == 2
    assert "not controllable" in capsys.readouterr().err


def test_digital_runs_are_judged_against_the_controllers_quantisation_floor():
    """With encoders a loop never comes to rest: the Furuta LQR ends a few counts from
    upright with ~0.1 rad/s of ripple, over the fixed 0.05 rad/s tolerance. Judged against
    its own floor the small initial condition converges; exact states are judged as before."""
    from rtctl.sim.region import FLOOR_MARGIN, digital_scenario, judged_scenario, outcomes
    from rtctl.sim.rollout import OUTCOME_CONVERGED

    plant = plants.get("furuta")
    kind, gains = load_controller("tuned-lqr", plant)
    kernel = load_kernel(plant, kind=kind)
    buf = kernel.new_buffer(gains, input_limit=plant.input_limit)  # its motor, as certified
    exact = exact_scenario(plant)
    assert judged_scenario(kernel, buf, exact) == (exact, None)

    fixed = digital_scenario(plant, accel_noise=gains.accel_noise)  # the filter it was designed with
    judged, floor = judged_scenario(kernel, buf, fixed)
    assert floor is not None and np.all(np.isfinite(floor))
    np.testing.assert_array_equal(judged.tol, np.maximum(fixed.tol, FLOOR_MARGIN * floor))
    assert np.any(judged.tol > fixed.tol)          # the velocity ripple is over 0.05 rad/s
    assert np.all(floor[:plant.n] < 0.05)          # but the angles stay within a few counts
    # Against the fixed tolerance the verdict is a lottery on the ripple's phase at the end:
    # some small conditions "fail" between ones that "converge". Against the floor, none fails.
    x0s = np.outer([0.005, 0.01, 0.02, 0.03, 0.05, 0.07, 0.1], plant.initial_state())
    assert np.any(outcomes(kernel, buf, x0s, fixed)[:, 0] != OUTCOME_CONVERGED)
    assert np.all(outcomes(kernel, buf, x0s, judged)[:, 0] == OUTCOME_CONVERGED)


@pytest.mark.heavy
@pytest.mark.parametrize("name, expected_failure, phrase", [
    ("tora", "not converged", "does not settle even in 120 s"),  # 4 x the TORA's 30 s span
    ("furuta", "psi near-singular", "the trajectory meets psi = 0 at t ="),
    ("acrobot", "non-finite", "the law itself diverges (in continuous time too)"),
    # the book's VTOL zero dynamics have a pole at +89 1/s: rounding grows 1e7-fold by
    # t = 0.19 s, so whether psi vanishes or the run blows up first is the last bit's call
    # (it was psi = 0 at 0.191 s before the law's z1 gained its bounded h)
    ("vtol", "non-finite", "the law itself diverges (in continuous time too)"),
])
def test_every_failure_of_the_books_gains_comes_with_its_why(name, expected_failure, phrase):
    from rtctl.design.certificate import BOOK_SCALES
    from rtctl.sim.diagnosis import diagnose
    from rtctl.sim.region import recovery
    from rtctl.design.evaluate import book_direction

    plant = plants.get(name)
    kind, gains = load_controller("book", plant)
    kernel = load_kernel(plant, kind=kind)
    buf = kernel.new_buffer(gains, input_limit=plant.input_limit)
    scenario = exact_scenario(plant)
    r = recovery(kernel, buf, book_direction(plant), scenario, BOOK_SCALES)
    assert r.failure == expected_failure
    assert phrase in diagnose(kernel, buf, r.failure_scale * book_direction(plant), scenario, r.failure)


def test_a_slow_loop_is_told_apart_from_one_that_never_settles():
    from rtctl.sim.diagnosis import diagnose

    plant = plants.get("cartpole")
    kind, gains = load_controller("tuned-lqr", plant)
    kernel = load_kernel(plant, kind=kind)
    buf = kernel.new_buffer(gains, input_limit=plant.input_limit)
    short = exact_scenario(plant, duration_s=0.6)  # far too short to settle from 0.1 rad (it takes ~2 s)
    why = diagnose(kernel, buf, np.array(plant.initial_state()), short, "not converged")
    assert why.startswith("slow rather than unstable: it settles in")


def test_a_residual_motion_over_the_caps_is_not_a_floor():
    """The book's inertia-wheel gains let the pendulum fall and the wheel race even from
    3 counts off upright: that motion must not widen the tolerance into 'converged'."""
    from rtctl.sim.region import digital_scenario, floor_within_caps, judged_scenario

    plant = plants.get("iwp")
    kind, gains = load_controller("book", plant)
    kernel = load_kernel(plant, kind=kind)
    buf = kernel.new_buffer(gains)
    fixed = digital_scenario(plant, accel_noise=gains.accel_noise)  # the filter it was designed with
    judged, floor = judged_scenario(kernel, buf, fixed)
    assert floor is not None and not floor_within_caps(floor)
    np.testing.assert_array_equal(judged.tol, fixed.tol)


@pytest.mark.heavy
@pytest.mark.parametrize("name", ["cartpole", "crane"])
def test_the_peers_best_seeds_the_law_at_the_peers_own_linear_closed_loop(name):
    """The law is searched on the peer's weights; the peer's best point, mapped into the
    law's coordinates (no integral action, no saturation), is the LQR's closed loop, and
    the law's search evaluates it in its first population."""
    from rtctl.design.families import LqrFamily, WeightedLawFamily
    from rtctl.design.tune import law_start

    plant = plants.get(name)
    dt = 1e-3
    peer_family = LqrFamily(plant, plant.input_limit, dt, digital=True)
    law_family = WeightedLawFamily(plant, plant.input_limit, dt, law_start(plant, plant.input_limit, dt),
                                   digital=True)
    rng = np.random.default_rng(0)
    matched = 0
    for _ in range(30):  # weights about Bryson's: where the law's pole split is realisable, the LQR's loop
        theta = peer_family.start() + rng.normal(0.0, 1.0, len(peer_family.start()))
        lqr, law = peer_family.candidate(theta), law_family.candidate(law_family.from_peer(theta))
        if law.gains is None:
            continue  # (z1, z2)'s pair not realisable by c1, c2: refused, never a wrong controller
        assert law.gains.lam == 0.0 and not law.gains.sat and law.accel_noise == lqr.accel_noise
        def ordered(poles):
            return sorted(poles, key=lambda z: (round(z.real, 6), round(z.imag, 6)))

        np.testing.assert_allclose(ordered(law.poles), ordered(lqr.poles), rtol=1e-6, atol=1e-9)
        matched += 1
    assert matched >= 3

    config = small_config(plant, 1, budget=12)
    peer = tune_lqr(plant, config)
    seeded = tune(plant, config, peer=peer)
    assert peer.theta is not None and seeded.evaluations == peer.evaluations


@pytest.mark.heavy
def test_reach_puts_the_axis_laws_in_front_only_when_the_chain_recovers_more():
    """`rtctl tune --reach`: the law found keeps its certified region at the end of a chain
    whose front is the axis objective's design; the composition is kept only when it
    recovers more of the 2-D grid and reaches at least as far from rest, and the note
    gives both sides' figures."""
    from dataclasses import replace

    from rtctl.design.certificate import Grid2D
    from rtctl.design.run import TuneRequest, make_plan, reach_in_front
    from rtctl.controller.gains import ChainGains

    plant = plants.get("cartpole")
    request = TuneRequest(plant="cartpole", budget=12, limit=False, reach=True)
    plan = make_plan(request)
    g = plan.grid  # the comparison's 2-D region on 9 x 9 of the grid's span (the certificate's 25 x 25)
    plan = replace(plan, grid=Grid2D(g.index, np.linspace(g.q_values[0], g.q_values[-1], 9),
                                     np.linspace(g.p_values[0], g.p_values[-1], 9)))
    _, shipped = load_controller("tuned", plant)
    final = shipped.stages[-1].gains if isinstance(shipped, ChainGains) else shipped
    gains, note = reach_in_front(plan, request, final)
    fig = note["figures"]
    better = (fig["chain"]["region_share"] > fig["law"]["region_share"]
              and fig["chain"]["largest_from_rest"] >= fig["law"]["largest_from_rest"])
    assert note["kept"] == better and note["law_rho"] > 0
    if note["kept"]:
        assert isinstance(gains, ChainGains) and gains.stages[-1].gains == final
        assert gains.stages[-1].rho == pytest.approx(note["law_rho"])
    else:
        assert gains is final


def test_reach_outside_the_region_objective_is_refused_with_why(capsys):
    assert main(["tune", "crane", "--reach", "--no-limit"]) == 2
    assert "--reach puts laws in front of a region design" in capsys.readouterr().err


@pytest.mark.parametrize("name", ["vtol", "cartpole"])
def test_the_book_objectives_search_has_the_bound_of_h_and_maps_it_both_ways(name):
    """With ``output_bound`` the law's family has one more knob per actuated coordinate,
    ``log bound_i``: its widest value is the linear h (no hsat), anything narrower is the
    bound 1/hsat, and a design packs back to the coordinates it came from."""
    from rtctl.design.run import TuneRequest, make_plan
    from rtctl.design.families import MAX_WIDTH, MIN_BOUND, LawFamily
    from rtctl.design.tune import law_start, output_bound_searched

    plant = plants.get(name)
    assert output_bound_searched(make_plan(TuneRequest(plant=name, objective="book")).objective)
    assert not output_bound_searched(make_plan(TuneRequest(plant=name, objective="region")).objective)
    start = law_start(plant, plant.input_limit, 1e-3)
    plain = LawFamily(plant, start, digital=False, poles=False)
    bounded = LawFamily(plant, start, digital=False, poles=False, output_bound=True)
    assert [n for n in bounded.names if n not in plain.names] == [f"log bound_{i}" for i in range(plant.n2)]
    t = bounded.start()
    assert not bounded.gains(t).hsat                       # the start is the linear h
    at = bounded.names.index("log bound_0")
    t[at] = np.log(0.5)
    g = bounded.gains(t)
    assert g.hsat[0] == pytest.approx(2.0)                  # bound 0.5: hsat = 1/0.5
    np.testing.assert_allclose(bounded._pack(g, 0.03), t)   # and back
    lo, hi = bounded.bounds()[at]
    assert (lo, hi) == pytest.approx((np.log(MIN_BOUND), np.log(MAX_WIDTH)))


def test_peer_excess_is_zero_when_no_worse_and_sums_each_figure_relative_to_the_peer():
    from rtctl.design.evaluate import Evaluation, peer_excess

    peer = Evaluation(score=0.45, value=0.0, settle_s=2.0, rms_input=0.07, slowest_pole=-2.0, final_offset=1e-3,
                      peak_input=6.0, swing_s=None, violations={})
    assert peer_excess(peer, settle=1.9, rms=0.06, pole=-2.5, offset=5e-4) == 0.0
    # 10% slower, 20% noisier, a pole 25% nearer the axis, twice the offset
    assert peer_excess(peer, settle=2.2, rms=0.084, pole=-1.5, offset=2e-3) == pytest.approx(0.1 + 0.2 + 0.25 + 1.0)
    blind = Evaluation(score=0.45, value=0.0, settle_s=None, rms_input=float("inf"), slowest_pole=0.1,
                       final_offset=0.0, peak_input=6.0, swing_s=None, violations={})
    assert peer_excess(blind, settle=9.0, rms=1.0, pole=0.5, offset=1.0) == 0.0  # nothing of the peer's to compare


def test_among_equal_scores_the_law_prefers_a_design_no_worse_than_its_peer():
    """The tie-break: with the peer's best as the reference, a design that is quieter and
    settles sooner than the peer beats one that settles a little sooner still but is 20%
    noisier; the term never outweighs one point of the region's grid."""
    from rtctl.design.evaluate import PEER_EXCESS_CAP, PEER_TIE, Evaluator
    from rtctl.design.families import LqrFamily

    plant = plants.get("cartpole")
    config = small_config(plant, 0)
    family = LqrFamily(plant, plant.input_limit, 1e-3, digital=False)
    peer = Evaluator(load_kernel(plant, kind="lqr"), family, config)._value(0.45, 2.0, 0.07, -2.0, 1e-3, 6.0, None)
    ev = Evaluator(load_kernel(plant, kind="lqr"), family, config, reference=peer)
    dominating = ev._value(0.45, 1.95, 0.069, -2.1, 9e-4, 6.0, None)
    noisier = ev._value(0.45, 1.5, 0.084, -2.1, 9e-4, 6.0, None)
    assert dominating.value < noisier.value
    unreferenced = Evaluator(load_kernel(plant, kind="lqr"), family, config)
    assert unreferenced._value(0.45, 1.5, 0.084, -2.1, 9e-4, 6.0, None).value < \
        unreferenced._value(0.45, 1.95, 0.069, -2.1, 9e-4, 6.0, None).value  # without it, the other way round
    assert PEER_TIE * PEER_EXCESS_CAP < 0.25 / 81



@pytest.mark.heavy
def test_certify_recomputes_a_files_certificate_and_keeps_its_controller_and_search_note(tmp_path, capsys,
                                                                                         cheap_certificates):
    """`rtctl tune PLANT --certify LAW PEER`: no search; the same controllers written back
    with today's certificate (and the comparison), the search note of the file kept."""
    import tomllib

    from rtctl.controller.gains import tuned_path

    plant = plants.get("vtol")
    law_file, peer_file = tuned_path(plant), tuned_path(plant).with_name("vtol-lqr.toml")
    out, peer_out = tmp_path / "law.toml", tmp_path / "peer.toml"
    assert main(["tune", "vtol", "--certify", str(law_file), str(peer_file), "--no-limit",
                 "--out", str(out), "--peer-out", str(peer_out)]) == 0
    assert "the law beside its LQR peer" in capsys.readouterr().out
    old, new = (tomllib.loads(p.read_text()) for p in (law_file, out))
    assert new["gains"] == old["gains"] and new.get("estimator") == old.get("estimator")
    old_peer, new_peer = (tomllib.loads(p.read_text()) for p in (peer_file, peer_out))
    assert new_peer["lqr"]["K"] == old_peer["lqr"]["K"]
    search = new["certificate"]["search"]
    assert search["seed"] == old["certificate"]["search"]["seed"] and search["recertified"].endswith(str(law_file))
    assert search["commands"] == [f"rtctl tune vtol --certify {law_file} {peer_file} --no-limit --out {out} "
                                  f"--peer-out {peer_out}"]  # the file recorded none before this one
    assert "beside_shipped" not in new["certificate"]  # a recertified file is not set beside itself
    assert any(row["figure"].startswith("settling") for row in new["certificate"]["comparison"])


@pytest.mark.parametrize("extra,words", [
    (["--reach"], "--certify certifies the files as they are"),
    (["rtctl/tuned/vtol.toml"], "two law files"),
])
def test_certify_refuses_a_search_option_or_two_laws(capsys, extra, words):
    assert main(["tune", "vtol", "--no-limit", "--certify", "rtctl/tuned/vtol.toml", *extra]) == 2
    assert words in capsys.readouterr().err


def test_certify_names_a_bad_file(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text("[controller]\nkind = 'backstepping'\n[gains]\nK = [[1.0]]\nc1 = 1\nc2 = 1\n")
    assert main(["tune", "cartpole", "--no-limit", "--certify", str(bad)]) == 2
    assert capsys.readouterr().err == f"rtctl: error: {bad}: missing gains.lambda\n"


@pytest.mark.heavy
def test_certify_an_lqr_file_alone_writes_an_lqr_file_and_order_does_not_matter(tmp_path, capsys,
                                                                                  cheap_certificates):
    plant = plants.get("vtol")
    alone = tmp_path / "alone.toml"
    assert main(["tune", "vtol", "--no-limit", "--certify", "rtctl/tuned/vtol-lqr.toml", "--out", str(alone)]) == 0
    assert load_controller(str(alone), plant)[0] == "lqr"
    law = tmp_path / "law.toml"
    assert main(["tune", "vtol", "--no-limit", "--certify", "rtctl/tuned/vtol-lqr.toml", "rtctl/tuned/vtol.toml",
                 "--out", str(law)]) == 0
    assert load_controller(str(law), plant)[0] == "backstepping"


def test_a_search_that_builds_no_law_is_a_clear_error_not_a_traceback(monkeypatch):
    """Furuta under 1 N m: every candidate of the law's search failed, and the certificate
    used to die on ``None.as_dict()``."""
    from rtctl.design import run as design_run
    from rtctl.design.evaluate import Evaluation

    failed = Evaluation(value=math.inf, score=0.0, rms_input=0.0, slowest_pole=0.0, settle_s=None,
                        final_offset=math.inf, peak_input=math.inf, swing_s=None,
                        violations={"peak input": True, "settling": True})

    def no_law(plant, config, progress, **kwargs):
        return design_run.TuneResult(kind="backstepping", gains=None, accel_noise=None, evaluation=failed, start=None,
                                     start_evaluation=None, evaluations=288, runs=0, seconds=0.0, population=36,
                                     generations=7)

    monkeypatch.setattr(design_run, "tune", no_law)
    request = design_run.TuneRequest(plant="furuta", input_limit=(1.0,), peer=False, limit=False, budget=36)
    with pytest.raises(ValueError, match=r"furuta: the law's search found no gains to certify in 288 evaluations "
                                         r"\(the best one: peak input, settling\)"):
        design_run.run_tune(request)
