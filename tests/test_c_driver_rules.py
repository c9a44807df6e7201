"""driver_rules.h is generated from driver_rules.py and the DBC, and committed: it must not drift."""

from __future__ import annotations

import re

from firmware_protocol import driver_rules
from firmware_protocol.c_codegen import C_DIR, DRIVER_RULES_FILE, generate_driver_rules


def test_the_committed_driver_rules_header_is_what_the_generator_writes(tmp_path):
    fresh = generate_driver_rules(tmp_path).read_text()
    assert (C_DIR / DRIVER_RULES_FILE).read_text() == fresh, \
        "firmware_protocol/c/driver_rules.h is stale: run python -m firmware_protocol.c_codegen"


def test_the_header_carries_the_python_values():
    text = (C_DIR / DRIVER_RULES_FILE).read_text()
    value = {m[1]: int(m[2]) for m in re.finditer(r"#define (\w+)\s+\(?(-?\d+)u?\)?", text)}
    assert value["DRIVER_ARM_TIMEOUT_US"] == driver_rules.ARM_TIMEOUT_US
    assert value["DRIVER_STATUS_PERIOD_US"] == driver_rules.STATUS_PERIOD_MS * 1000
    assert value["DRIVER_POWER_PERIOD_US"] == driver_rules.POWER_PERIOD_MS * 1000
    assert value["DRIVER_STALE_COMMANDS_MAX"] == driver_rules.STALE_COMMANDS_MAX
    assert value["DRIVER_MOTOR_FORCE_LIMIT_MN"] == round(driver_rules.MOTOR_FORCE_LIMIT_N * 1000)
    assert value["DRIVER_BOOT_WATCHDOG_TIMEOUT_US"] == driver_rules.BOOT_WATCHDOG_CONFIG.timeout_us
