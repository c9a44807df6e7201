"""The two-rig test's verdict over its attempts (tests/test_two_rigs.py), with the runs and the
machine probe replaced: a software failure fails at once; stalls are tried again; five stalls
skip only when the machine by itself stalls past the watchdog, and fail otherwise."""

from __future__ import annotations

import pytest

import tests.test_two_rigs as two_rigs

BALANCED = {"node": 0, "balanced": True, "verdict": "balanced"}
STALLED = {"node": 1, "balanced": False, "verdict": "FAULT: driver fault: WATCHDOG", "fault": "driver fault: WATCHDOG"}
BROKEN = {"node": 1, "balanced": False, "verdict": "FAULT: the law's kernel failed", "fault": "kernel status 2"}


@pytest.fixture(autouse=True)
def _no_table(monkeypatch):
    monkeypatch.setattr(two_rigs, "format_results", lambda results: "")


def _runs(*outcomes):
    calls = []

    def run(where):
        calls.append(where)
        return [BALANCED, outcomes[min(len(calls), len(outcomes)) - 1]]

    return run, calls


def test_a_failure_that_is_not_a_stall_fails_at_the_first_attempt(tmp_path, monkeypatch):
    monkeypatch.setattr(two_rigs, "machine_stall_ms", lambda s: pytest.fail("no probe for a software failure"))
    run, calls = _runs(BROKEN)
    with pytest.raises(AssertionError, match="other than by a stall"):
        two_rigs._until_both_balance(run, tmp_path)
    assert len(calls) == 1


def test_a_stall_is_tried_again_until_one_attempt_balances(tmp_path, monkeypatch):
    monkeypatch.setattr(two_rigs, "machine_stall_ms", lambda s: pytest.fail("no probe when an attempt balanced"))
    run, calls = _runs(STALLED, STALLED, BALANCED)
    assert two_rigs._until_both_balance(run, tmp_path)[1] is BALANCED and len(calls) == 3


def test_five_stalls_skip_only_when_the_machine_alone_stalls_past_the_watchdog(tmp_path, monkeypatch):
    run, calls = _runs(STALLED)
    monkeypatch.setattr(two_rigs, "machine_stall_ms", lambda s: 99.8)
    with pytest.raises(pytest.skip.Exception, match="woke 100 ms late"):
        two_rigs._until_both_balance(run, tmp_path)
    assert len(calls) == 5
    monkeypatch.setattr(two_rigs, "machine_stall_ms", lambda s: 1.8)
    with pytest.raises(AssertionError, match="the machine alone stalled at most 1.8 ms"):
        two_rigs._until_both_balance(run, tmp_path)
