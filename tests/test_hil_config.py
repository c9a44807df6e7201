"""HIL config: defaults, validation errors that name the key and the range, the example files."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

from hil.cli import build_parser, main
from hil.config import ConfigError, HilConfig, config_from_mapping, describe_keys, load_config

ROOT = Path(__file__).resolve().parent.parent
EXAMPLES = sorted((ROOT / "hil" / "examples").glob("*.toml"))


def test_defaults_are_the_book_rig():
    config = config_from_mapping({})
    assert config == HilConfig()
    assert config.rig.plant == "cartpole" and config.rig.internal_hz == 10_000.0
    assert config.driver.hard_limit_n == 16.5
    assert config.encoders.cart_counts_per_m == 51200.0 and config.encoders.pend_counts_per_rev == 2048
    assert (config.transport.interface, config.transport.channel, config.transport.port) == \
        ("udp_multicast", "239.74.163.2", 43113)


@pytest.mark.parametrize(("document", "names"), [
    ({"rig": {"internal_hz": 5000.0}}, ["rig.internal_hz", "greater than or equal to 10000", "5000.0"]),
    ({"rig": {"node_id": 64}}, ["rig.node_id", "less than or equal to 63", "64"]),
    ({"rig": {"plant": "vtol"}}, ["rig.plant", "vtol", "cartpole"]),
    ({"rig": {"plant": "nope"}}, ["rig.plant", "nope"]),
    ({"rig": {"params": {"mass": 1.0}}}, ["rig.params", "mass"]),
    ({"rig": {"initial": {"phi": 1.0}}}, ["rig.initial", "phi"]),
    ({"driver": {"hard_limit_n": 20.0}}, ["driver.hard_limit_n", "16.5"]),
    ({"driver": {"force_limit_n": 10.0, "hard_limit_n": 8.0}}, ["driver.force_limit_n", "driver.hard_limit_n"]),
    ({"driver": {"lag_ms": "fast"}}, ["driver.lag_ms", "number"]),
    ({"driver": {"speed": 1}}, ["driver", "speed"]),
    ({"transport": {"kind": "usb"}}, ["transport.kind", "'can' or 'serial'", "usb"]),
    ({"transport": {"interface": "socketcan", "netns": True}}, ["transport.netns"]),
    ({"faults": {"tx_loss_rate": 1.5}}, ["faults.tx_loss_rate", "less than or equal to 1", "1.5"]),
    ({"faults": {"corrupt_rate": 0.1}}, ["faults.corrupt_rate", "serial"]),
    ({"faults": {"latency_jitter": "normal"}}, ["faults.latency_jitter_us"]),
    ({"faults": {"driver_fault": [{"at_s": 1.0, "fault": "WATCHDOG"}]}}, ["faults.driver_fault[0].fault"]),
    ({"scenario": [{"kind": "param", "name": "zz"}]}, ["scenario[0].name", "zz"]),
    ({"scenario": [{"kind": "push", "force_n": 1.0}]}, ["scenario[0].duration_s"]),
    ({"scenario": [{"kind": "kick"}]}, ["scenario[0].kind"]),
    ({"outputs": {}}, ["outputs"]),
])
def test_errors_name_the_key_and_what_is_allowed(document, names):
    with pytest.raises(ConfigError) as error:
        config_from_mapping(document)
    for name in names:
        assert name in str(error.value)


def test_every_example_config_loads(tmp_path):
    assert len(EXAMPLES) >= 3
    plants = {load_config(path).rig.plant for path in EXAMPLES}
    assert {"cartpole", "crane"} <= plants
    kinds = {load_config(path).transport.kind for path in EXAMPLES}
    assert kinds == {"can", "serial"}


def test_bad_toml_and_missing_files_are_config_errors(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[rig\nplant = 1")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_config(bad)
    with pytest.raises(ConfigError, match="cannot read"):
        load_config(tmp_path / "missing.toml")


def test_cli_reports_config_errors_with_exit_status_2(tmp_path, capsys):
    path = tmp_path / "hil.toml"
    path.write_text("[faults]\ntx_loss_rate = 2.0\n")
    assert main(["--config", str(path)]) == 2
    assert "faults.tx_loss_rate" in capsys.readouterr().err


def test_help_documents_every_option_and_every_key(capsys):
    help_text = build_parser().format_help()
    for option in ("--config", "--ready-file", "--duration", "--idle-exit", "--netns", "--truth", "--record-steps",
                   "--summary", "--seed", "--bench", "--help-config"):
        assert option in help_text
    assert main(["--help-config"]) == 0
    keys = capsys.readouterr().out
    assert keys == describe_keys() + "\n"
    for key in ("internal_hz", "lag_ms", "deadband_n", "pend_offset_counts", "tx_loss_rate", "glitch_rate",
                "delta_rate", "record_steps"):
        assert key in keys


def test_hil_imports_only_plants_firmware_protocol_and_libraries():
    for path in (ROOT / "hil").glob("*.py"):
        tree = ast.parse(path.read_text(), str(path))
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                names = [alias.name for alias in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0:
                names = [node.module or ""]
            else:
                continue
            assert "rtctl" not in {n.split(".")[0] for n in names}, f"{path.name} imports {names}"


def test_rig_driver_chooses_the_firmware_and_names_a_bad_choice():
    from hil.config import ConfigError, config_from_mapping

    assert config_from_mapping({}).rig.driver == "python"
    assert config_from_mapping({"rig": {"driver": "c"}}).rig.driver == "c"
    with pytest.raises(ConfigError, match="rig.driver"):
        config_from_mapping({"rig": {"driver": "rust"}})
