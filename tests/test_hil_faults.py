"""Seeded fault injection: rates within binomial bounds, reproducible per seed, each kind counted."""

from __future__ import annotations

import math

import pytest

from firmware_protocol import SerialStreamDecoder, Sensor, DriverState, encode_serial
from hil.config import FaultSection
from hil.faults import FaultInjector, corrupt_frame

N = 20_000


def binomial_bounds(n: int, p: float, sigmas: float = 5.0) -> tuple[float, float]:
    sd = math.sqrt(n * p * (1 - p))
    return n * p - sigmas * sd, n * p + sigmas * sd


@pytest.mark.parametrize("rate", [0.01, 0.2, 0.5])
def test_tx_loss_count_is_within_binomial_bounds(rate):
    injector = FaultInjector(FaultSection(seed=3, tx_loss_rate=rate), serial=False)
    lost = sum(injector.tx("SENSOR").drop for _ in range(N))
    low, high = binomial_bounds(N, rate)
    assert low <= lost <= high
    assert injector.counters["tx_lost"] == lost and injector.counters["tx_frames"] == N


def test_rx_loss_duplicates_and_reordering_are_counted_and_within_bounds():
    injector = FaultInjector(FaultSection(seed=4, rx_loss_rate=0.1, duplicate_rate=0.05, reorder_rate=0.02),
                             serial=False)
    rx = sum(injector.rx_lost("SYNC") for _ in range(N))
    decisions = [injector.tx("SENSOR") for _ in range(N)]
    for count, rate in ((rx, 0.1), (sum(d.duplicate for d in decisions), 0.05), (sum(d.reorder for d in decisions), 0.02)):
        low, high = binomial_bounds(N, rate)
        assert low <= count <= high
    assert injector.counters["rx_lost"] == rx
    assert injector.counters["tx_duplicated"] == sum(d.duplicate for d in decisions)


def _fates(seed: int, interleave_status: bool) -> list[bool]:
    injector = FaultInjector(FaultSection(seed=seed, tx_loss_rate=0.3), serial=False)
    fates = []
    for k in range(2000):
        if interleave_status and k % 7 == 0:
            injector.tx("STATUS")  # heartbeats interleave differently run to run
        fates.append(injector.tx("SENSOR").drop)
    return fates


def test_same_seed_same_fates_whatever_other_frames_interleave():
    assert _fates(11, False) == _fates(11, True) == _fates(11, False)
    assert _fates(11, False) != _fates(12, False)


def test_latency_is_fixed_plus_jitter_of_the_chosen_kind():
    uniform = FaultInjector(FaultSection(latency_fixed_us=500, latency_jitter="uniform", latency_jitter_us=200),
                            serial=False)
    delays = [uniform.tx("SENSOR").delay_s for _ in range(5000)]
    assert min(delays) >= 500e-6 and max(delays) < 700e-6
    assert sum(delays) / len(delays) == pytest.approx(600e-6, rel=0.02)
    normal = FaultInjector(FaultSection(latency_fixed_us=1000, latency_jitter="normal", latency_jitter_us=100),
                           serial=False)
    delays = sorted(normal.tx("SENSOR").delay_s for _ in range(5000))
    assert delays[2500] == pytest.approx(1000e-6, rel=0.02)
    assert (delays[3750] - delays[1250]) == pytest.approx(2 * 0.6745 * 100e-6, rel=0.1)  # interquartile range
    assert normal.summary()["tx_delayed"] == 5000


def test_corruption_only_on_serial_and_every_corrupted_frame_is_rejected():
    can_side = FaultInjector(FaultSection(corrupt_rate=1.0), serial=False)
    assert can_side.tx("SENSOR").corrupt_at is None
    injector = FaultInjector(FaultSection(seed=9, corrupt_rate=0.25), serial=True)
    sensor = Sensor(1, 2, 3, 4, DriverState.IDLE, False, False)
    decoder = SerialStreamDecoder()
    decoded = 0
    for _ in range(4000):
        decision = injector.tx("SENSOR")
        decoded += len(decoder.feed(corrupt_frame(encode_serial(sensor), decision)))
    corrupted = injector.counters["tx_corrupted"]
    low, high = binomial_bounds(4000, 0.25)
    assert low <= corrupted <= high
    # CRC-16 catches every single-byte error: exactly the untouched frames get through.
    assert decoded == 4000 - corrupted and decoder.stats.rejected >= corrupted


def test_encoder_glitches_come_in_bursts_of_the_configured_length():
    injector = FaultInjector(FaultSection(seed=2, glitch_rate=0.01, glitch_samples=4, glitch_counts=30,
                                          glitch_channel="pend"), serial=False)
    offsets = [injector.glitch() for _ in range(N)]
    assert all(cart == 0 for cart, _ in offsets)
    glitched = [pend != 0 for _, pend in offsets]
    assert all(abs(pend) <= 30 for _, pend in offsets)
    bursts = injector.counters["glitch_bursts"]
    assert sum(glitched) == injector.counters["glitched_sensors"] == 4 * bursts
    # A burst starts only outside one: expected N p / (1 + (L - 1) p) starts.
    expected = N * 0.01 / (1 + 3 * 0.01)
    assert abs(bursts - expected) < 5 * math.sqrt(expected)
    runs = "".join("1" if g else "0" for g in glitched).split("0")
    assert all(len(run) % 4 == 0 for run in runs)  # back-to-back bursts join, never a partial one


def test_no_faults_configured_means_nothing_is_drawn_or_changed():
    injector = FaultInjector(FaultSection(), serial=True)
    assert not injector.active
    assert injector.glitch() == (0, 0) and not injector.rx_lost("SYNC")
    decision = injector.tx("SENSOR")
    assert not (decision.drop or decision.duplicate or decision.reorder) and decision.delay_s == 0.0


def test_a_reordered_frame_swaps_with_its_successor_even_after_a_burst():
    """After a stall the rig answers a burst of SYNCs at once, and the injected latency
    queues all the SENSORs. A frame chosen for reordering must still only swap with the
    next one: held back before its latency, it used to overtake every frame queued ahead."""
    from types import SimpleNamespace

    from tests.protocol_reference import SequenceTracker
    from hil.faults import TxDecision
    from hil.server import RigServer

    class Injector:
        active = True

        def __init__(self):
            self.k = 0

        def tx(self, lane):
            self.k += 1
            return TxDecision(False, False, self.k == 11, 0.002, None, 1)  # the 11th frame is reordered

    sent = []
    endpoint = SimpleNamespace(send=lambda msg, decision=None: sent.append(msg.cycle))
    rig = SimpleNamespace(injector=Injector(), h=1e-4, config=SimpleNamespace(rig=SimpleNamespace(pace_chunk_ms=1.0)))
    server = RigServer(rig, endpoint)
    burst = [Sensor(cycle=k, cart_counts=0, pend_counts=0, driver_time_us=0, state=DriverState.ENABLED,
                    command_missed=False, watchdog_armed=True) for k in range(20)]
    server._queue(burst, now=0)
    assert sent == []                       # all still inside their 2 ms
    server._flush_delayed(3_000_000)
    assert sent == list(range(10)) + [11, 10] + list(range(12, 20))
    tracker = SequenceTracker()
    for cycle in sent:
        tracker.observe(cycle)
    assert tracker.late == 1
