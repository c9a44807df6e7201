"""The LQR peer given the law's structure: a reach front of LQRs (a chain of LQRs), a
rest stage behind it, its chain's last stage polished holding its set; and what each side's
structure and searches cost, set side by side."""

import math

import numpy as np
import pytest

import plants
from rtctl.controller.gains import LqrChainGains, load_controller
from rtctl.controller.linear import linearise
from rtctl.design.certificate_text import effort, format_certificate
from rtctl.design.chain import lqr_chain_of, region_matrix
from rtctl.design.polish import lqr_loop
from rtctl.design.rest_stage import REST_SCALE, rest_stage_loop
from rtctl.design.run import TuneRequest, _config, design_chain, make_plan, reach_in_front
from rtctl.controller.kernel import load_kernel
from rtctl.design.tune import tune_lqr

PLANT = plants.get("cartpole")
PEER = "rtctl/tuned/cartpole-lqr.toml"


def _poly(K) -> np.ndarray:
    lin = linearise(PLANT)
    return np.real(np.poly(np.linalg.eigvals(lin.A - lin.B @ np.asarray(K))))


@pytest.fixture(scope="module")
def setting():
    _, peer = load_controller(PEER, PLANT)
    plan = make_plan(TuneRequest(plant="cartpole"))
    digital = next(s for s in plan.scenarios if s.estimator is not None)
    return peer, plan, digital


def test_the_peers_rest_stage_starts_behind_it_at_its_poles_slowed_inside_a_set_it_holds(setting):
    peer, plan, digital = setting
    loop, why = rest_stage_loop(PLANT, peer, plan.objective.scenario, plan.input_limit, digital, kind="lqr")
    assert why == "" and loop.kind == "lqr" and loop.screen
    cand = loop.make(loop.x0)
    assert isinstance(cand, LqrChainGains) and len(cand.stages) == 2 and cand.accel_noise == peer.accel_noise
    assert cand.stages[0].gains.K == peer.K and math.isinf(cand.stages[0].rho)
    slowed = np.real(np.poly(np.linalg.eigvals(linearise(PLANT).A - linearise(PLANT).B @ np.asarray(peer.K))
                             * REST_SCALE))
    assert np.allclose(_poly(cand.K), slowed, rtol=1e-6)
    assert 0 < cand.stages[1].rho < 1.0
    held = loop.make(np.concatenate([loop.x0[:-1], [math.log(0.01)]]))
    assert loop.certified(held)  # a small set, at the peer's poles slowed: held (a sampled certificate)
    wide = loop.make(np.concatenate([loop.x0[:-1], [math.log(1.0)]]))
    assert not loop.certified(wide)  # the whole unit ellipsoid is not


def test_a_chain_of_lqrs_polishes_its_last_stage_and_keeps_its_front(setting):
    peer, plan, _ = setting
    kernel = load_kernel(PLANT, kind="lqr")
    front = replace_k(peer, 2.0)
    P = region_matrix(kernel, peer, None)
    chain = lqr_chain_of([(front, math.inf, np.zeros((4, 4))), (peer, 0.004, P)])
    chain = type(chain)(stages=chain.stages, accel_noise=peer.accel_noise)
    loop = lqr_loop(PLANT, chain, plan.objective.scenario, plan.input_limit)
    same = loop.make(loop.x0)
    assert same.stages[0] == chain.stages[0] and np.allclose(same.K, peer.K, rtol=1e-6)
    faster = loop.make(loop.x0 + np.array([0.3, 0.3, 0.3, 0.3, 0.0]))
    assert faster.stages[0] == chain.stages[0] and faster.stages[1].rho == 0.004
    assert not np.allclose(faster.K, peer.K, rtol=1e-3)


def replace_k(gains, factor: float):
    from dataclasses import replace

    return replace(gains, K=tuple(tuple(factor * v for v in row) for row in gains.K))


def test_an_lqrs_region_is_the_lyapunov_ellipsoid_of_its_closed_loop():
    """region_matrix serves an LQR by its kernel: P solves the scaled Lyapunov equation of A - B K."""
    import scipy.linalg

    _, peer = load_controller(PEER, PLANT)
    P = region_matrix(load_kernel(PLANT, kind="lqr"), peer, None)
    lin = linearise(PLANT)
    A = lin.A - lin.B @ np.asarray(peer.K)
    want = scipy.linalg.solve_continuous_lyapunov(A.T, -np.eye(4))
    assert np.allclose(P, want / np.max(np.linalg.eigvalsh(want)), rtol=1e-4, atol=1e-8)


def test_effort_counts_the_structure_and_every_search_of_a_design():
    cert = {"gains": {"stages": [{}, {}, {}]},
            "search": {"evaluations": 320, "chain": {"history": [{"stages": 1}, {"stages": 2, "evaluations": 40}]},
                       "reach": {"evaluations": 372}, "polish": {"evaluations": 64},
                       "rest_stage": {"evaluations": 160}}}
    assert effort(cert) == {"structure": "chain of 3", "stages": 3, "evaluations": 956, "evaluations_by_search": {
        "search": 320, "chain": 40, "reach": 372, "polish": 64, "rest_stage": 160}}
    assert effort({"gains": {"K": [[1.0]]}, "search": {"evaluations": 300}})["structure"] == "single"


def test_the_comparison_prints_each_sides_structure_and_evaluations():
    import tomllib

    law = tomllib.loads(open("rtctl/tuned/cartpole.toml").read())["certificate"]
    peer = tomllib.loads(open(PEER).read())["certificate"]
    law["peer"], law["comparison"] = peer, [{"figure": "x", "law": 1.0, "lqr": 2.0, "better": "lower"}]
    lines = format_certificate(law).splitlines()
    structure = next(ln for ln in lines if ln.startswith("  structure "))
    assert structure.split()[-4:] == ["chain", "of", "3", "single"]
    evaluations = next(ln for ln in lines if "candidates evaluated" in ln).split()
    assert int(evaluations[-2]) == effort(law)["evaluations"] and int(evaluations[-1]) == effort(peer)["evaluations"]


@pytest.mark.heavy
def test_the_peers_reach_front_is_searched_and_kept_as_the_laws_is(monkeypatch):
    """--reach for the peer: the axis objective's LQR (and a chain of LQRs in front of it),
    put in front of the peer, kept only if it recovers more of the grid and reaches as far;
    the note says what it found and what it cost either way."""
    plan = make_plan(TuneRequest(plant="cartpole", budget=12, limit=False))
    request = TuneRequest(plant="cartpole", budget=12, limit=False, reach=True)
    config = _config(plan, request)
    peer = tune_lqr(PLANT, config)
    from rtctl.design.run import _with_accel

    gains, note = reach_in_front(plan, request, _with_accel(peer), kind="lqr")
    assert note["front_stages"] >= 1 and note["evaluations"] >= 12 and "LQRs" in note["method"]
    figures = note["figures"]
    kept = (figures["chain"]["region_share"] > figures["law"]["region_share"]
            and figures["chain"]["largest_from_rest"] >= figures["law"]["largest_from_rest"])
    assert note["kept"] == kept
    assert isinstance(gains, LqrChainGains) == kept
    if kept:
        assert gains.stages[-1].gains.K == _with_accel(peer).K and gains.accel_noise == _with_accel(peer).accel_noise


@pytest.mark.heavy
def test_a_chain_of_lqrs_is_designed_stage_by_stage_on_the_chains_score():
    axis = TuneRequest(plant="cartpole", budget=12, limit=False, objective="axis")
    plan = make_plan(axis)
    config = _config(plan, axis)
    first = tune_lqr(PLANT, config)
    gains, note = design_chain(plan, config, first, axis, None, max_stages=2, kind="lqr")
    assert note["history"][0] == {"stages": 1, "score": first.score}
    second = note["history"][1]
    if "stopped" not in second:
        assert second["evaluations"] == 12 or second["evaluations"] > 0
        assert (isinstance(gains, LqrChainGains) and len(gains.stages) == 2) == (second["score"] > first.score)


def test_a_claim_at_rest_is_made_only_where_every_set_of_starts_agrees():
    from rtctl.design.certificate_text import spread_claims

    rows = spread_claims({"rms_input_at_rest": [0.056, 0.057, 0.056], "x_wander_at_rest": [0.003, 0.005, 0.004]},
                         {"rms_input_at_rest": [0.073, 0.075, 0.074], "x_wander_at_rest": [0.004, 0.004, 0.004]})
    assert [(r["law_lower_in"], r["claim"]) for r in rows] == [(3, "law lower"), (1, "within the spread")]
    assert spread_claims({"a": [2.0, 3.0]}, {"a": [1.0, 1.0]})[0]["claim"] == "LQR lower"


def test_the_first_set_of_starts_is_the_certificates_and_another_set_moves_the_figures(monkeypatch):
    from rtctl.design import certificate
    from rtctl.sim.region import scenario_for

    monkeypatch.setattr(certificate, "REST_S", 12.0)
    _, peer = load_controller(PEER, PLANT)
    plan = make_plan(TuneRequest(plant="cartpole"))
    digital = next(s for s in plan.scenarios if s.estimator is not None)
    spread = certificate.rest_spread(PLANT, "lqr", peer, digital, plan.input_limit, 2)
    perf = certificate.performance(PLANT, "lqr", peer, scenario_for(PLANT, digital, peer.accel_noise), plan.input_limit)
    assert spread["rms_input_at_rest"][0] == perf["rms_input_at_rest"]
    assert spread["x_wander_at_rest"][0] == perf["x_wander_at_rest"]
    assert spread["rms_input_at_rest"][1] != spread["rms_input_at_rest"][0]
    assert not np.allclose(certificate.rest_starts(PLANT, digital, seed=1), certificate.rest_starts(PLANT, digital))


def test_spread_is_refused_without_a_peer_or_with_one_set(capsys):
    from rtctl.cli import main

    assert main(["tune", "cartpole", "--no-limit", "--spread", "1"]) == 2
    assert "--spread N needs at least 2 sets" in capsys.readouterr().err
    assert main(["tune", "cartpole", "--no-limit", "--lqr", "--spread", "4"]) == 2
    assert "--spread sets the law beside its peer" in capsys.readouterr().err
