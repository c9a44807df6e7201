"""rtctl demo names a stall beside a fault: the daemon's status and summary carry ``stall``
(its longest loop stall and SENSOR gap, and one sentence when a stall outlasted the
driver's watchdog); the demo prints that sentence, and copes with a daemon that has none."""

from rtctl.demo import RunResult, _stall_hint, stall_text

TEXT = ("the loop stalled 190 ms, more than the 60 ms watchdog: another real-time task ran on CPU 1, "
        "pid 4242 (python3, FIFO 80)")
STALL = {"loop_ms": 190.0, "loop_cycle": 4300, "sensor_gap_ms": 191.0, "sensor_gap_cycle": 4321,
         "watchdog_ms": 60.0, "text": TEXT}


def test_the_sentence_is_taken_from_the_summary_or_status():
    assert stall_text({"stall": STALL}) == TEXT


def test_no_sentence_when_the_stall_was_short_or_the_key_is_absent():
    assert stall_text({"stall": {**STALL, "text": None}}) is None
    assert stall_text({"stall": {**STALL, "text": ""}}) is None
    assert stall_text({"stall": None}) is None
    assert stall_text({}) is None


def test_the_verdict_hint_carries_it_beside_the_fault():
    assert _stall_hint(RunResult("tuned", stall=TEXT)) == f" ({TEXT})"
    assert _stall_hint(RunResult("tuned")) == ""
    assert RunResult("tuned", stall=TEXT).row()["stall"] == TEXT  # and the report's JSON has it
