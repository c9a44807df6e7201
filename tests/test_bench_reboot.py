"""On the lockstep HIL bench: the driver reboots while the law balances. The daemon trips
naming the reboot (the driver's own boot left the motor coasting), and introduces the
driver again before anything could be enabled; it does not mistake the reboot for a
driver that 'left ENABLED'."""

from __future__ import annotations

from tests.rig_runs import batch_run, daemon_sections, rig_doc


def test_a_driver_that_reboots_while_balancing_is_a_trip_naming_the_reboot(tmp_path):
    doc = rig_doc(initial={"theta": 0.02}, lockstep=True, faults={"driver_reboot_at_s": [2.0]})
    summary, log, truth = batch_run(tmp_path, doc, daemon_sections(lockstep=True), 5.0)
    reasons = [str(r) for r in truth["transition_reason"]]
    assert "reboot" in reasons, reasons
    rebooted_at = float(truth["transition_t"][reasons.index("reboot")])
    assert abs(rebooted_at - 2.0) < 0.01
    reason = summary["fault"]["reason"]
    assert reason.startswith("driver rebooted ("), reason
    assert summary["mode"] == "FAULT"
