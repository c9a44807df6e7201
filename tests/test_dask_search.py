"""rtctl tune --dask: the searches' populations on a Dask scheduler, the same designs as in
this process; plants and kernels travel to the workers by name."""

import pickle

import numpy as np
import pytest

import plants
from rtctl.controller.kernel import load_kernel
from rtctl.design.run import TuneRequest, _config, make_plan
from rtctl.design.tune import tune, tune_lqr

CARTPOLE = plants.get("cartpole")


def test_a_plant_and_a_kernel_travel_by_name():
    assert pickle.loads(pickle.dumps(CARTPOLE)) is CARTPOLE
    kernel = load_kernel(CARTPOLE, {"m": 0.1}, kind="lqr")
    again = pickle.loads(pickle.dumps(kernel))
    assert again.kind == "lqr" and np.array_equal(again.params, kernel.params) and again.module is kernel.module
    assert again.params[list(CARTPOLE.params).index("m")] == 0.1


def test_a_plant_that_is_not_the_registrys_is_refused_rather_than_sent_as_another():
    from dataclasses import replace

    other = replace(CARTPOLE, name=CARTPOLE.name)  # equal in every field, but not the registry's object
    with pytest.raises(TypeError, match="only the registry's plant"):
        pickle.dumps(other)


@pytest.mark.heavy
def test_the_searches_on_a_dask_cluster_find_the_designs_found_here():
    """The LQR peer's search and the law's (seeded by the peer), budget 24: the same best
    point, score, figures and evaluation count on a LocalCluster of two worker processes."""
    distributed = pytest.importorskip("dask.distributed")
    request = TuneRequest(plant="cartpole", budget=24, limit=False)
    plan = make_plan(request)
    config = _config(plan, request)
    peer = tune_lqr(CARTPOLE, config)
    law = tune(CARTPOLE, config, peer=peer)
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as cluster:
        remote_config = _config(plan, TuneRequest(plant="cartpole", budget=24, limit=False,
                                                  dask=cluster.scheduler_address))
        remote_peer = tune_lqr(CARTPOLE, remote_config)
        remote_law = tune(CARTPOLE, remote_config, peer=remote_peer)
    for here, there in ((peer, remote_peer), (law, remote_law)):
        assert np.array_equal(here.theta, there.theta)
        assert here.evaluation == there.evaluation and here.gains == there.gains
        assert (here.evaluations, here.runs) == (there.evaluations, there.runs)
