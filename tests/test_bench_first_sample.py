"""On the lockstep HIL bench: a rig whose pendulum encoder counts 65536 a turn, zeroed
hanging (its upright at 32768 counts, next to the 16-bit wire's wrap), caught and balanced
held at +0.1 rad as at -0.1 rad. Before the first sample was reduced, +0.1 rad read as
-6.18 rad and the catch never came."""

from __future__ import annotations

import pytest

from tests.rig_runs import batch_run, daemon_sections, rig_doc

ENCODERS = {"pend_counts_per_rev": 65536, "pend_offset_counts": 32768}


@pytest.mark.heavy
@pytest.mark.parametrize("theta", [0.1, -0.1])
def test_an_encoder_zeroed_at_the_wire_s_wrap_is_caught_either_side_of_upright(tmp_path, theta):
    doc = rig_doc(initial={"theta": theta}, lockstep=True, encoders=ENCODERS)
    summary, log, _ = batch_run(tmp_path, doc, daemon_sections(lockstep=True, encoders=ENCODERS), 4.0)
    assert summary["fault"] is None, summary["fault"]
    assert summary["performance"]["balanced_s"] > 3.0, summary["performance"]
