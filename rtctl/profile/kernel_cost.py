"""Kernel cost: ns per cycle of the loop's one compiled call, beside the law alone in Numba."""

from __future__ import annotations

import time

import numpy as np

import firmware_protocol as fp

from ..config import RigConfig


def kernel_cost(cfg: RigConfig, calls: int = 50_000, repeats: int = 5) -> dict[str, float | str]:
    """ns per cycle of the loop's one compiled call (its cycle decision on one SENSOR frame
    while the law runs: decode, estimate, law, checks, COMMAND frame) from Python, as the
    loop calls it; and the kernel alone called from compiled code (the floor)."""
    from numba import njit

    from ..runtime.decision_io import SEND
    from ..controller.cycle_estimator import LAST_CYCLE
    from ..runtime.cycle_decision import OFFER_DECIDED
    from ..runtime.loop import ControlLoop, Mode

    loop = ControlLoop(cfg, link=None)  # the loop's own decision and kernel; no cycle runs
    decision = loop.decision
    sensor = fp.encode_serial(fp.Sensor(cycle=7, cart_counts=0, pend_counts=6, driver_time_us=0,
                                        state=fp.DriverState.ENABLED, command_missed=False, watchdog_armed=True),
                              cfg.rig.node_id)
    decision.prepare(int(Mode.RUNNING), 7, 7, True, 0.0, 0.0)
    est = loop.estimator.state
    if not (decision.offer_frame(sensor) == OFFER_DECIDED and decision.code == SEND):
        raise RuntimeError("the cycle decision did not take a plain SENSOR frame: the profile cannot time it")
    buf = loop.buf.copy()
    step = loop.kernel.module.step

    @njit(nogil=True)
    def floor_loop(b, n):  # the kernel called from compiled code: no Python call overhead
        s = 0
        for _ in range(n):
            s += step(b)
        return s

    floor_loop(buf, 10)
    offer = decision.offer_frame
    py, jit = [], []
    for _ in range(repeats):
        t = time.perf_counter_ns()
        for _ in range(calls):
            est[LAST_CYCLE] = 6.0  # SENSOR(7) is new again: each call folds it and decides (~60 ns of this)
            offer(sensor)
        py.append((time.perf_counter_ns() - t) / calls)
        t = time.perf_counter_ns()
        floor_loop(buf, calls)
        jit.append((time.perf_counter_ns() - t) / calls)
    return {"loop_call_ns": float(np.median(py)), "njit_floor_ns": float(np.median(jit)),
            "plant": loop.plant.name, "controller": loop.controller_kind}
