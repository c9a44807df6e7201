"""A tune's result beside the shipped controller file: the figures on which the shipped
file is ahead, and the commands its certificate records as having made it."""

from __future__ import annotations

import copy
import tomllib

import pytest

import plants
from rtctl.controller.gains import tuned_path
from rtctl.design.shipped import beside_shipped, format_beside_shipped, shipped_file


def _shipped_certificate(name: str) -> dict:
    return tomllib.loads(tuned_path(plants.get(name)).read_text())["certificate"]


def test_the_shipped_certificate_itself_is_as_good_on_every_figure():
    cert = _shipped_certificate("cartpole")
    entry = beside_shipped(plants.get("cartpole"), "backstepping", cert)
    assert entry["shipped_ahead_on"] == [] and entry["figures"] > 15
    assert format_beside_shipped("law", entry) == (f"beside the shipped rtctl/tuned/cartpole.toml (law): this run is "
                                                   f"as good on all {entry['figures']} figures")


def test_a_worse_run_lists_the_figures_and_the_commands_that_made_the_shipped_file():
    cert = copy.deepcopy(_shipped_certificate("cartpole"))
    cert["regions_2d"]["digital"]["share"] = 0.472          # smaller: the shipped is ahead
    cert["performance"]["digital"]["rms_input_at_rest"] = 0.085  # louder: the shipped is ahead
    cert["performance"]["digital"]["settle_s"] = None      # never settles: the shipped is ahead
    cert["performance"]["exact"]["settle_s"] = 0.5         # faster: this run is ahead there
    entry = beside_shipped(plants.get("cartpole"), "backstepping", cert)
    figures = {r["figure"]: (r["this_run"], r["shipped"]) for r in entry["shipped_ahead_on"]}
    assert set(figures) == {"2-D region share (digital)", "RMS input at rest (digital)",
                            "settling from the book's condition (digital) [s]"}
    assert figures["2-D region share (digital)"][0] == 0.472
    text = format_beside_shipped("law", entry)
    assert "the shipped file is ahead on 3 of" in text and "never" in text
    assert "    rtctl tune cartpole --certify rtctl/tuned/cartpole.toml rtctl/tuned/cartpole-lqr.toml --polish " \
           "--rest-stage" in text
    assert text.index("--reach") < text.index("--rest-stage")  # in the order they ran


def test_the_peer_is_set_beside_the_shipped_peer_and_a_file_without_commands_says_so():
    entry = beside_shipped(plants.get("vtol"), "lqr", tomllib.loads(
        tuned_path(plants.get("vtol")).with_name("vtol-lqr.toml").read_text())["certificate"])
    assert entry["file"] == "rtctl/tuned/vtol-lqr.toml" and entry["shipped_ahead_on"] == []
    worse = copy.deepcopy(_shipped_certificate("vtol"))
    worse["roa_estimate"]["exact"]["largest_theta0"] = 0.0
    text = format_beside_shipped("law", beside_shipped(plants.get("vtol"), "backstepping", worse))
    assert "largest theta0 from rest (exact)" in text
    assert "its certificate does not record the commands that made it" in text


def test_a_plant_without_a_shipped_file_or_a_certificate_without_figures_has_nothing_beside_it():
    assert shipped_file(plants.get("usv"), "backstepping") is None
    assert beside_shipped(plants.get("usv"), "backstepping", _shipped_certificate("cartpole")) is None
    assert beside_shipped(plants.get("cartpole"), "backstepping", {"plant": "cartpole"}) is None


RAIL_FREE = ("rtctl/tuned/rail-free/cartpole.toml", "rtctl/tuned/rail-free/cartpole-lqr.toml")


def test_the_rail_free_pair_ships_with_the_command_that_made_it():
    from rtctl.controller.gains import load_controller

    for path, kind in zip(RAIL_FREE, ("backstepping", "lqr")):
        assert load_controller(path, plants.get("cartpole"))[0] == kind
        cert = tomllib.loads(open(path).read())["certificate"]
        assert cert["search"]["commands"][0].startswith("rtctl tune cartpole --no-state-limits")
        assert "|x0| <=" not in cert["limit"]["method"] and "regions_2d" not in cert  # no rail: no cart bound


@pytest.mark.heavy
def test_the_rail_free_figures_in_the_docs_are_what_certifying_the_shipped_pair_gives(capsys):
    """docs/tuning.md's table: the largest theta0 from rest without the rail, again."""
    import json

    from rtctl.cli import main

    assert main(["tune", "cartpole", "--no-state-limits", "--no-limit", "--certify", *RAIL_FREE, "--json"]) == 0
    cert = json.loads(capsys.readouterr().out)
    for mine, path in ((cert, RAIL_FREE[0]), (cert["peer"], RAIL_FREE[1])):
        shipped = tomllib.loads(open(path).read())["certificate"]["roa_estimate"]
        for sc in ("exact", "digital"):
            assert mine["roa_estimate"][sc]["largest_theta0"] == pytest.approx(shipped[sc]["largest_theta0"], abs=2e-3)
    assert round(cert["roa_estimate"]["exact"]["largest_theta0"], 3) == 0.416
    assert round(cert["peer"]["roa_estimate"]["exact"]["largest_theta0"], 3) == 0.338


LIKE_PEER = "rtctl/tuned/like-for-like/cartpole-lqr.toml"


def test_the_like_for_like_peer_ships_as_a_chain_of_lqrs_with_what_made_it():
    """The peer given the law's structure (docs/tuning.md, "Like for like"): a reach front, its
    last stage polished, a rest stage; three LQRs, run by the LQR kernel."""
    from rtctl.controller.gains import LqrChainGains, load_controller

    kind, gains = load_controller(LIKE_PEER, plants.get("cartpole"))
    assert kind == "lqr" and isinstance(gains, LqrChainGains) and len(gains.stages) == 3
    search = tomllib.loads(open(LIKE_PEER).read())["certificate"]["search"]
    assert "--reach --seed 1" in search["commands"][0] and "--polish --rest-stage" in search["commands"][1]
    assert search["reach"]["kept"] and search["polish"]["kept"] and search["rest_stage"]["kept"]


@pytest.mark.heavy
def test_the_like_for_like_peer_recertifies_to_its_figures(capsys):
    import json

    from rtctl.cli import main

    assert main(["tune", "cartpole", "--no-limit", "--certify", LIKE_PEER, "--json"]) == 0
    cert = json.loads(capsys.readouterr().out)
    shipped = tomllib.loads(open(LIKE_PEER).read())["certificate"]
    assert cert["controller"] == "lqr-chain"
    assert cert["regions_2d"]["digital"]["share"] == pytest.approx(shipped["regions_2d"]["digital"]["share"], abs=0.002)
    assert cert["performance"]["digital"]["rms_input_at_rest"] == pytest.approx(
        shipped["performance"]["digital"]["rms_input_at_rest"], rel=0.01)
