"""The worst case over declared model error (rtctl.design.robust, ``rtctl robust``)."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

import plants
from rtctl.controller.gains import load_controller
from rtctl.controller.kernel import load_kernel
from rtctl.controller.linear import linearise
from rtctl.design.certificate import Grid2D, regions_2d
from rtctl.design.robust import (ParameterBox, default_parameter_box, parse_parameter_box, robust_certificate,
                                 slowest_pole)
from rtctl.sim.region import digital_scenario, judged_scenario, scenario_for

CARTPOLE = plants.get("cartpole")
SMALL_GRID = Grid2D(1, np.linspace(-0.25, 0.25, 5), np.linspace(-1.0, 1.0, 5))


def test_the_default_box_varies_what_a_lab_does_not_know_and_holds_gravity():
    box = default_parameter_box(CARTPOLE)
    ranges = {name: (lo, hi) for name, lo, hi in box.ranges}
    p = CARTPOLE.params
    assert set(ranges) == {"M", "m", "l", "J", "b"}  # g is known; b_theta is 0 in the model
    assert ranges["M"] == pytest.approx((0.9 * p["M"], 1.1 * p["M"]))
    assert ranges["l"] == pytest.approx((0.95 * p["l"], 1.05 * p["l"]))
    assert ranges["J"] == pytest.approx((0.8 * p["J"], 1.2 * p["J"]))
    assert ranges["b"] == pytest.approx((0.5 * p["b"], 2.0 * p["b"]))


def test_a_box_is_changed_by_factors_by_values_and_held_fixed():
    box = parse_parameter_box("b=0.2:5, J=0.012..0.016, l=1:1", CARTPOLE)
    ranges = {name: (lo, hi) for name, lo, hi in box.ranges}
    assert ranges["b"] == pytest.approx((0.01, 0.25))
    assert ranges["J"] == pytest.approx((0.012, 0.016))
    assert "l" not in ranges and "M" in ranges  # held; the default's others kept
    assert parse_parameter_box("b_theta=0..0.002", CARTPOLE).as_dict()["b_theta"] == [0.0, 0.002]


@pytest.mark.parametrize("text, says", [("Q=0.9:1.1", "NAME one of"), ("M=0.9", "NAME=LO:HI"),
                                        ("M=a:b", "must be numbers"), ("M=1.2:0.8", "low <= high")])
def test_a_bad_box_is_refused_by_name(text, says):
    with pytest.raises(ValueError, match=says):
        parse_parameter_box(text, CARTPOLE)


def test_the_vectors_are_the_nominal_every_corner_and_seeded_samples_inside():
    box = ParameterBox((("M", 1.0, 1.2), ("l", 0.4, 0.5)))
    vectors, labels = box.vectors(CARTPOLE, samples=6, seed=3)
    names = list(CARTPOLE.params)
    iM, il = names.index("M"), names.index("l")
    assert labels == ["nominal"] + ["corner"] * 4 + ["sample"] * 6
    assert np.array_equal(vectors[0], np.array(CARTPOLE.param_vector()))
    assert {(v[iM], v[il]) for v in vectors[1:5]} == {(1.0, 0.4), (1.0, 0.5), (1.2, 0.4), (1.2, 0.5)}
    inside = vectors[5:]
    assert np.all((inside[:, iM] >= 1.0) & (inside[:, iM] <= 1.2) & (inside[:, il] >= 0.4) & (inside[:, il] <= 0.5))
    others = [i for i in range(len(names)) if i not in (iM, il)]
    assert np.array_equal(inside[:, others], np.broadcast_to(vectors[0, others], (6, len(others))))
    again, _ = box.vectors(CARTPOLE, samples=6, seed=3)
    assert np.array_equal(again, vectors)


def test_the_slowest_pole_is_the_peers_closed_loop_on_the_true_plant():
    """For the LQR peer (tau = -K x) the linearised loop on a plant of other parameters is
    eig(A_true - B_true K): the numerical Jacobian of the compiled loop must give it."""
    kind, gains = load_controller("tuned-lqr", CARTPOLE)
    kernel = load_kernel(CARTPOLE, kind=kind)
    buf = kernel.new_buffer(gains, input_limit=CARTPOLE.input_limit)
    true = np.array(CARTPOLE.param_vector({"M": 1.3, "m": 0.08, "b": 0.1}))
    lin = linearise(CARTPOLE, list(true))
    expected = np.max(np.linalg.eigvals(lin.A - lin.B @ np.asarray(gains.K)).real)
    assert slowest_pole(kernel, buf, true) == pytest.approx(expected, abs=1e-4)
    nominal = linearise(CARTPOLE)
    assert slowest_pole(kernel, buf, kernel.params) == pytest.approx(
        np.max(np.linalg.eigvals(nominal.A - nominal.B @ np.asarray(gains.K)).real), abs=1e-4)
    assert abs(expected - np.max(np.linalg.eigvals(nominal.A - nominal.B @ np.asarray(gains.K)).real)) > 1e-3


@pytest.mark.heavy
def test_the_worst_case_names_the_corner_that_breaks_a_controller_and_the_nominal_is_the_certificates():
    """A box wide enough to break the law (a cart three times heavier) reports the loss at
    that corner; its nominal region is the certificate's own on the same grid."""
    kind, gains = load_controller("tuned", CARTPOLE)
    box = ParameterBox((("M", CARTPOLE.params["M"], 3.0 * CARTPOLE.params["M"]),))
    result = robust_certificate(CARTPOLE, [("law", kind, gains)], box, samples=1, grid=SMALL_GRID)
    law = result["controllers"]["law"]
    sc = scenario_for(CARTPOLE, digital_scenario(CARTPOLE), getattr(gains, "accel_noise", None))
    kernel = load_kernel(CARTPOLE, kind=kind)
    judged, _ = judged_scenario(kernel, kernel.new_buffer(gains, input_limit=CARTPOLE.input_limit), sc)
    certified = regions_2d(CARTPOLE, kind, gains, [judged], CARTPOLE.input_limit, SMALL_GRID)
    assert law["region_share"]["nominal"] == pytest.approx(certified[judged.name]["share"])
    assert law["region_share"]["worst"] < law["region_share"]["nominal"] - 0.1
    assert law["region_share"]["worst_at"] == {"M": pytest.approx(3.0)}
    assert law["largest_theta0"]["worst"] < law["largest_theta0"]["nominal"]
    assert result["vectors"] == {"nominal": 1, "corners": 2, "samples": 1, "seed": 0}


@pytest.mark.heavy
def test_rtctl_robust_prints_both_sides_and_writes_its_json_and_plot(tmp_path):
    out = tmp_path / "robust"
    done = subprocess.run([sys.executable, "-m", "rtctl.cli", "robust", "cartpole", "--box", "l=1:1,J=1:1,b=1:1,m=1:1",
                           "--samples", "0", "--grid-points", "5", "--out", str(out)],
                          capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr
    assert "chain nominal" in done.stdout and "LQR worst" in done.stdout
    assert "2-D region recovered" in done.stdout and "RMS F at rest [N]" in done.stdout
    saved = json.loads((out / "cartpole.json").read_text())
    assert saved["box"] == {"M": [pytest.approx(1.008), pytest.approx(1.232)]}
    assert set(saved["controllers"]) == {"chain", "LQR"}
    assert (out / "cartpole.png").stat().st_size > 10_000


@pytest.mark.parametrize("args, says", [(["--box", "Q=1:2"], "--box"), (["--law", "nope.toml"], "--law"),
                                        (["--box", "M=1:1,m=1:1,l=1:1,J=1:1,b=1:1"], "no parameter is varied")])
def test_rtctl_robust_refuses_bad_input_before_any_work(args, says, tmp_path):
    done = subprocess.run([sys.executable, "-m", "rtctl.cli", "robust", "cartpole", *args, "--out", str(tmp_path)],
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 2
    assert says in done.stderr
    assert not list(tmp_path.iterdir())


def test_a_candidate_scored_robustly_scores_the_worst_of_the_model_and_the_plants_given():
    """tune --robust's evaluator: the score is the worst over the model and plant_params."""
    from dataclasses import replace

    from rtctl.design.evaluate import Evaluator, TuneConfig
    from rtctl.design.families import LqrFamily
    from rtctl.design.run import TuneRequest, make_plan

    plan = make_plan(TuneRequest(plant="cartpole"))
    config = TuneConfig(objective=plan.objective, input_limit=plan.input_limit, budget=12)
    sc = plan.objective.scenario
    family = LqrFamily(CARTPOLE, plan.input_limit, 1.0 / sc.rate_hz, digital=True, accel0=0.03)
    kernel = load_kernel(CARTPOLE, kind="lqr")
    start = np.atleast_2d(family.start())
    nominal = Evaluator(kernel, family, config).evaluate(start)[0]
    same = Evaluator(kernel, family, replace(config, plant_params=(tuple(CARTPOLE.param_vector()),))).evaluate(start)[0]
    heavy = tuple(CARTPOLE.param_vector({"M": 3.0 * CARTPOLE.params["M"]}))
    worst = Evaluator(kernel, family, replace(config, plant_params=(heavy,))).evaluate(start)[0]
    assert same.score == pytest.approx(nominal.score)
    assert worst.score < nominal.score - 0.05
    assert worst.settle_s == pytest.approx(nominal.settle_s)  # the constraints stay the model's


@pytest.mark.parametrize("args, says", [(["--robust-box", "M=0.9:1.1"], "give it too"),
                                        (["--robust", "--robust-box", "Q=1:2"], "--robust-box"),
                                        (["--robust", "--robust-corners", "0"], "at least 1")])
def test_tune_refuses_robust_options_that_make_no_sense(args, says):
    done = subprocess.run([sys.executable, "-m", "rtctl.cli", "tune", "cartpole", *args], capture_output=True,
                          text=True, timeout=120)
    assert done.returncode == 2
    assert says in done.stderr


@pytest.mark.heavy
def test_tune_robust_records_its_corners_and_certifies_both_over_the_box():
    done = subprocess.run([sys.executable, "-m", "rtctl.cli", "tune", "cartpole", "--robust", "--robust-box",
                           "m=1:1,l=1:1,J=1:1,b=1:1", "--robust-corners", "1", "--robust-samples", "0", "--budget", "12",
                           "--no-limit", "--json"], capture_output=True, text=True, timeout=1200)
    assert done.returncode == 0, done.stderr[-2000:]
    cert = json.loads(done.stdout)
    corners = cert["search"]["robust"]["corners"]
    assert len(corners) == 1 and set(corners[0]["factors"]) == {"M"}
    assert corners[0]["factors"]["M"] == pytest.approx(0.9) or corners[0]["factors"]["M"] == pytest.approx(1.1)
    for side in (cert, cert["peer"]):
        robust = side["robust"]
        assert robust["vectors"] == {"nominal": 1, "corners": 2, "samples": 0, "seed": 0}
        assert 0.0 < robust["region_share"]["worst"] <= robust["region_share"]["nominal"]
        assert robust["region_share"]["nominal"] == pytest.approx(side["regions_2d"]["digital"]["share"])


def test_a_box_of_many_parameters_runs_a_seeded_draw_of_its_corners():
    acrobot = plants.get("acrobot")
    box = default_parameter_box(acrobot)
    assert len(box.ranges) == 8  # 256 corners
    vectors, labels = box.vectors(acrobot, samples=0, seed=1, max_corners=20)
    assert labels.count("corner") == 20
    lo = np.array([lo for _, lo, _ in box.ranges])
    hi = np.array([hi for _, _, hi in box.ranges])
    index = [list(acrobot.params).index(name) for name in box.names]
    at_corner = np.isclose(vectors[1:, index], lo) | np.isclose(vectors[1:, index], hi)
    assert at_corner.all()
    assert len({tuple(v) for v in vectors[1:]}) == 20  # distinct
    again, _ = box.vectors(acrobot, samples=0, seed=1, max_corners=20)
    assert np.array_equal(again, vectors)


@pytest.mark.heavy
def test_the_box_on_a_dask_cluster_gives_the_local_figures():
    """rtctl robust --dask: one task a parameter vector on a LocalCluster of two worker
    processes, the same figures as in this process, to the bit."""
    distributed = pytest.importorskip("dask.distributed")
    kind, gains = load_controller("tuned-lqr", CARTPOLE)
    box = ParameterBox((("M", 1.0, 1.3), ("b", 0.02, 0.1)))
    local = robust_certificate(CARTPOLE, [("LQR", kind, gains)], box, samples=1, grid=SMALL_GRID)
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as cluster:
        remote = robust_certificate(CARTPOLE, [("LQR", kind, gains)], box, samples=1, grid=SMALL_GRID,
                                    dask=cluster.scheduler_address)
    assert remote["per_vector"] == local["per_vector"]
    assert remote["controllers"] == local["controllers"]
    assert remote["ran_on"].startswith("the Dask scheduler at tcp://")


def test_a_parameter_the_model_leaves_at_zero_is_placed_by_value():
    box = parse_parameter_box("b_theta=0..0.002,M=1:1,m=1:1,l=1:1,J=1:1,b=1:1", CARTPOLE)
    from rtctl.design.robust import factors_of

    vectors, _ = box.vectors(CARTPOLE, samples=0)
    assert [factors_of(CARTPOLE, box, v) for v in vectors] == [{"b_theta": 0.0}, {"b_theta": 0.0},
                                                               {"b_theta": 0.002}]
