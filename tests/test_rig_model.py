"""The rig as the loop drives it, from the plant's declaration: channels, limits, clamp."""

from __future__ import annotations

import math

import pytest

from rtctl.config import RUNTIME_PLANTS, ConfigError, config_from_mapping
from rtctl.runtime.rig_model import check_setpoint, rig_model


def test_the_cartpole_reads_the_cart_in_metres_and_has_its_rail():
    rig = rig_model(config_from_mapping({}))
    assert (rig.actuated.name, rig.actuated.unit, rig.unactuated.name) == ("x", "m", "theta")
    assert rig.actuated.per_count == pytest.approx(1 / 51200.0)
    assert rig.unactuated.per_count == pytest.approx(2 * math.pi / 2048)
    assert rig.travel_limit == 0.42 and rig.input_limit == 6.0  # the plant's own 6 N
    assert rig.travel_window_counts() == int(0.42 * 1.15 * 51200)


def test_the_furuta_arm_is_an_angle_with_no_travel_limit():
    rig = rig_model(config_from_mapping({"rig": {"plant": "furuta"}}))
    assert (rig.actuated.name, rig.actuated.unit, rig.unactuated.name) == ("phi", "rad", "theta")
    assert rig.actuated.per_count == pytest.approx(2 * math.pi / 2048)  # a 2048-count encoder on the arm
    assert math.isinf(rig.travel_limit)
    assert rig.travel_window_counts() == 32767  # the driver's whole window
    assert rig.input_unit == "N m"


def test_only_two_coordinate_one_input_plants_run_on_the_rig():
    assert {"cartpole", "crane", "furuta", "iwp"} <= set(RUNTIME_PLANTS)
    assert "vtol" not in RUNTIME_PLANTS and "usv" not in RUNTIME_PLANTS


def test_a_set_point_names_the_actuated_coordinate_and_stays_inside_the_rail():
    rig = rig_model(config_from_mapping({}))
    assert check_setpoint(rig, "x", 0.1) == 0.1
    with pytest.raises(ConfigError, match="only the actuated coordinate x"):
        check_setpoint(rig, "theta", 0.1)
    with pytest.raises(ConfigError, match="outside the soft limits"):
        check_setpoint(rig, "x", 0.45)
    with pytest.raises(ConfigError, match="outside the soft limits"):
        check_setpoint(rig, "x", float("nan"))


def test_a_soft_limit_outside_the_plants_rail_is_refused():
    with pytest.raises(ConfigError, match="inside cartpole's travel limit"):
        rig_model(config_from_mapping({"safety": {"travel_soft_limit": 0.6}}))


def test_the_loop_runs_the_controller_files_filter_unless_the_config_names_one():
    """The certificate of a shipped controller is computed with its own [estimator]
    accel_noise; the loop runs that one (the config's 0), a configured value instead, and
    refuses a value so small the filter would ignore its encoders."""
    from rtctl.config import ConfigError, DEFAULT_ACCEL_NOISE, accel_noise_for, config_from_mapping
    from rtctl.controller.gains import load_controller

    import plants

    _, gains = load_controller("tuned", plants.get("cartpole"))
    assert gains.accel_noise and gains.accel_noise != DEFAULT_ACCEL_NOISE
    assert accel_noise_for(config_from_mapping({}), gains.accel_noise) == gains.accel_noise
    assert accel_noise_for(config_from_mapping({}), None) == DEFAULT_ACCEL_NOISE  # the book's gains name none
    assert accel_noise_for(config_from_mapping({"estimator": {"accel_noise": 0.5}}), gains.accel_noise) == 0.5
    with pytest.raises(ConfigError, match="estimator.accel_noise"):
        config_from_mapping({"estimator": {"accel_noise": 1e-6}})


@pytest.mark.parametrize(("section", "old", "new"), [
    ("safety", "cart_soft_limit_m", "travel_soft_limit"),
    ("reference", "setpoint_m", "setpoint"),
    ("reference", "amplitude_m", "amplitude"),
    ("reference", "rate_limit_m_s", "rate_limit"),
])
def test_a_config_with_a_cart_named_key_is_told_its_new_name(section, old, new):
    with pytest.raises(ConfigError, match=f"{section}.{old} is now {section}.{new}"):
        config_from_mapping({section: {old: 0.1}})


def test_the_furuta_arm_takes_a_set_point_in_radians_beyond_a_metre():
    cfg = config_from_mapping({"rig": {"plant": "furuta"}, "reference": {"setpoint": 1.5}})
    assert cfg.reference.setpoint == 1.5  # no travel limit on the arm: only the key's own range applies
    with pytest.raises(ConfigError, match="reference.setpoint must be inside safety.travel_soft_limit"):
        config_from_mapping({"reference": {"setpoint": 1.5}})  # the cart-pole's rail
