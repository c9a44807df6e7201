"""The chain's catch band: fitted inside the chain's recovered set, read by the runtime, and
what it buys the swing-up from the report's grid with a full turn allowed."""

from __future__ import annotations

import math

import numpy as np
import pytest

import plants
from plants.numeric import compiled_plant
from rtctl.config import config_from_mapping
from rtctl.controller.gains import TUNED_DIR
from rtctl.controller.swingup import NO_BAND, CatchBand, handover_ready, load_catch_band, load_swingup
from rtctl.design.catch_band import (BandSettings, design_band, fit_band, format_result, grid_axes, plot,
                                     swing_map)
from rtctl.design.swingup import chain_for
from rtctl.runtime.swing import swing_plan

PLANT = plants.get("cartpole")
SHIPPED = TUNED_DIR / "cartpole-swingup.toml"


def test_the_fit_finds_a_known_strip_and_nothing_outside_it():
    q, p = grid_axes(25)
    qq, pp = np.meshgrid(q, p, indexing="ij")
    caught = np.abs(qq + 0.2 * pp) <= 0.1 + 1e-12
    window = np.abs(qq) < 0.25
    band, count = fit_band(caught, q, p, window_rad=0.25)
    assert band.lead_s == pytest.approx(0.2, abs=0.02)  # the grid's steps leave a neighbouring lead as good
    inside = window & (np.abs(qq + band.lead_s * pp) <= band.band_rad)
    assert count == inside.sum() and caught[inside].all()  # every point of the band is caught
    assert count >= (window & caught).sum()  # and it holds every caught point of the window: the whole strip
    # a band a step wider takes in a point that is not caught
    assert not caught[window & (np.abs(qq + band.lead_s * pp) <= band.band_rad + 0.02)].all()


def test_the_fit_refuses_a_chain_that_recovers_nothing():
    q, p = grid_axes(9)
    with pytest.raises(ValueError, match="no catch band"):
        fit_band(np.zeros((9, 9), dtype=bool), q, p, window_rad=0.25)


def test_the_band_refuses_a_pendulum_passing_upright_fast_or_falling_away():
    P = compiled_plant(PLANT).params()
    band = CatchBand(0.27, 0.2)
    coming_up = (-0.2, 1.4)       # slowing towards upright: the chain can stop it
    passing = (-0.02, 1.4)        # about to pass upright fast
    falling_away = (0.1, 1.4)
    for wrapped, w in (coming_up, passing, falling_away):
        assert handover_ready(wrapped, w, P, 0.25, NO_BAND.lead_s, NO_BAND.band_rad)  # the window alone takes all
    assert handover_ready(*coming_up, P, 0.25, band.lead_s, band.band_rad)
    assert not handover_ready(*passing, P, 0.25, band.lead_s, band.band_rad)
    assert not handover_ready(*falling_away, P, 0.25, band.lead_s, band.band_rad)


def test_the_shipped_file_gives_the_law_and_the_peer_each_its_band(tmp_path):
    law, peer = load_catch_band(str(SHIPPED), "tuned"), load_catch_band(str(SHIPPED), "tuned-lqr")
    assert law is not None and peer is not None
    assert 0.0 < law.lead_s < 1.0 and 0.05 < law.band_rad < 0.4
    assert load_catch_band(str(SHIPPED), "some-other-controller.toml") is None
    bad = tmp_path / "bad.toml"
    bad.write_text('[swingup]\nkind = "energy"\n[swingup.catch.tuned]\nlead_s = 0.3\nband_rad = 3.0\n')
    with pytest.raises(ValueError, match=r"band_rad in \(0, pi/2\)"):
        load_catch_band(str(bad), "tuned")


@pytest.mark.parametrize("controller", ["tuned", "tuned-lqr"])
def test_the_rig_config_takes_the_band_of_its_own_controller(controller):
    cfg = config_from_mapping({"controller": {"gains": controller}, "swingup": {"gains": "tuned"}})
    sp = swing_plan(cfg, PLANT, 6.0, cfg.safety.travel_soft_limit)
    assert sp.band == load_catch_band(str(SHIPPED), controller)
    assert math.isfinite(sp.band.band_rad)


def test_a_controller_the_file_has_no_band_for_keeps_the_window_alone(tmp_path):
    other = tmp_path / "mine.toml"
    other.write_bytes((TUNED_DIR / "cartpole.toml").read_bytes())
    cfg = config_from_mapping({"controller": {"gains": str(other)}, "swingup": {"gains": "tuned"}})
    assert swing_plan(cfg, PLANT, 6.0, cfg.safety.travel_soft_limit).band == NO_BAND


def test_with_the_band_the_swing_up_recovers_grid_points_the_window_alone_loses():
    gains = load_swingup(str(SHIPPED))
    band = load_catch_band(str(SHIPPED), "tuned")
    chain = chain_for(PLANT, "tuned", 6.0)
    settings = BandSettings(points=5)
    q, p = grid_axes(5)
    with_band, _, peak = swing_map(PLANT, gains, chain, q, p, band, settings)
    alone, _, _ = swing_map(PLANT, gains, chain, q, p, NO_BAND, settings)
    assert with_band.all() and peak <= settings.travel_limit_m
    assert not alone.all()


def test_the_study_prints_the_band_and_the_shares_it_measured_and_draws_the_maps(tmp_path):
    result = design_band(PLANT, load_swingup(str(SHIPPED)), "tuned", BandSettings(points=5), with_limit=False)
    assert result.band_points > 0 and result.chain_map.shape == (5, 5)
    line = format_result(result)
    assert line.startswith("tuned: band |theta + ") and "of the grid, the swing-up and the catch" in line
    figure = tmp_path / "maps.png"
    plot([result], str(figure), BandSettings(points=5))
    assert figure.stat().st_size > 10_000
