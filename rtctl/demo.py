"""``rtctl demo``: the book's real-time experiment on the simulated rig, end to end.

The HIL rig runs as its own process and the lab daemon as another (the real loop,
link, wire and telemetry), placed on this machine's CPUs by :mod:`rtctl.placement`.
The operator's part is played through the control socket: ``arm``, a pause, ``start``.

Cart-pole (section 4.6.2, Fig. 4.34-4.36, time-compressed): the pendulum is held at
0.1 rad and let go when the controller first drives the cart; balance; an impulse
on the pendulum; then the cart tracks a +-0.1 m square wave. Crane (section 4.7,
Fig. 4.38-4.40): a 0.2 m cart move, then an impulse on the payload. Each controller
(the tuned law, then the tuned LQR peer) runs the same experiment; the table puts
them side by side, the figures are written to ``--out``. From hanging (``--from
hanging``, the cart-pole): the rig starts with the pendulum down, ``swingup``
instead of ``start``; the shipped swing-up swings it up and the law catches it.
"""

from __future__ import annotations

import math
import shutil
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .harness import DaemonProcess, HarnessError, RigProcess, daemon_config, socket_path
from .placement import MachinePlan, machine_plan


@dataclass(frozen=True)
class Experiment:
    """One plant's experiment: the rig's start, its scenario (times from the release),
    the daemon's reference, how long it runs, and what 'balanced' means."""

    plant: str
    initial: dict[str, float] | str  # a state, or "hanging"
    scenario: tuple[dict[str, Any], ...]
    reference: dict[str, Any]
    safety: dict[str, Any]
    duration_s: float
    impulse_s: float
    settle_window: tuple[float, float]    # the steady window before the impulse, from the catch
    tracking_switches: tuple[float, ...]  # reference switch times (from the catch) to judge tracking before
    steps: tuple[tuple[float, float], ...]  # (the reference starts to move, the next event): step settling
    recover_until: float  # the next event after the impulse: the recovery is judged up to it
    book: str
    # The payload hangs at rest: no hand to wait for, it is let go at `start` (SIGUSR1 to the
    # rig), so the scenario's clock starts with the run. The cart-pole's hand lets go when the
    # controller first pushes the cart.
    release_at_start: bool = False
    start_command: str = "start"  # or "swingup": from hanging, the swing then the catch
    shown_before_catch_s: float = 0.5  # the figures' time axis starts this long before the catch
    # when the scenario's clock starts (hil rig.scenario_clock): at the hand's release, or,
    # swinging up, when the pendulum first comes within 0.4 rad of upright (the catch)
    scenario_clock: str = "release"


EXPERIMENTS: dict[str, Experiment] = {
    "cartpole": Experiment(
        plant="cartpole", initial={"theta": 0.1},
        scenario=({"kind": "impulse", "at_s": 8.0, "delta_rate": 0.3},),
        reference={"kind": "square", "amplitude": 0.1, "period_s": 8.0, "start_s": 12.0},
        safety={},
        duration_s=28.0, impulse_s=8.0, settle_window=(4.0, 8.0), tracking_switches=(16.0, 20.0, 24.0, 28.0),
        steps=((12.0, 16.0), (16.0, 20.0), (20.0, 24.0), (24.0, 28.0)), recover_until=12.0,
        book="section 4.6.2 (Fig. 4.34-4.36): held at 0.1 rad, released at start; impulse at 8 s; "
             "+-0.1 m square wave from 12 s",
    ),
    "crane": Experiment(
        plant="crane", initial={"theta": 0.0},
        scenario=({"kind": "impulse", "at_s": 10.0, "delta_rate": 0.8},),
        reference={"kind": "step", "amplitude": 0.2, "start_s": 1.0, "rate_limit": 0.3},
        safety={"angle_window_rad": 1.2, "catch_angle_rad": 0.05, "catch_rate_rad_s": 0.1},
        duration_s=18.0, impulse_s=10.0, settle_window=(6.0, 10.0), tracking_switches=(10.0, 18.0),
        steps=((1.0, 10.0),), recover_until=18.0,
        book="section 4.7 (Fig. 4.38-4.40), time-compressed: 0.2 m cart move at 1 s; impulse on the payload at "
             "10 s (the book's 40 s)",
        release_at_start=True,
    ),
}

# From hanging: the swing-up (rtctl/tuned/cartpole-swingup.toml) and the catch, then the
# book's experiment as from upright, its times counted from the catch: the impulse 8 s after
# it (the rig's scenario clock starts as the pendulum comes within 0.4 rad of upright, where
# the law takes over), the square wave from 12 s.
FROM_HANGING: dict[str, Experiment] = {
    "cartpole": Experiment(
        plant="cartpole", initial="hanging", scenario=({"kind": "impulse", "at_s": 8.0, "delta_rate": 0.3},),
        reference={"kind": "square", "amplitude": 0.1, "period_s": 8.0, "start_s": 12.0},
        safety={}, duration_s=28.0, impulse_s=8.0, settle_window=(4.0, 8.0),
        tracking_switches=(16.0, 20.0, 24.0, 28.0), steps=((12.0, 16.0), (16.0, 20.0), (20.0, 24.0), (24.0, 28.0)),
        recover_until=12.0,
        book="from hanging: swingup (the shipped swing-up: the minimum-time plan tracked, 6 N, the cart within "
             "0.42 m), the law (or the peer) catches it; then section 4.6.2: impulse 8 s after the catch, +-0.1 m "
             "square wave from 12 s",
        start_command="swingup", shown_before_catch_s=8.0, scenario_clock="upright",
    ),
}
STARTS = ("upright", "hanging")

CONTROLLERS = {"tuned": "the tuned block backstepping law", "tuned-lqr": "the tuned LQR peer"}


@dataclass
class RunResult:
    """One controller's run: the figures of the table and where its files are."""

    controller: str
    balanced: bool = False
    verdict: str = ""
    caught_s: float | None = None
    rms_theta: float = math.nan
    peak_theta_after_impulse: float = math.nan
    recovery_s: float = math.nan
    rms_force: float = math.nan
    rms_force_at_rest: float = math.nan
    step_settling_s: float = math.nan
    tracking_rms_m: float = math.nan
    tracking_error_m: float = math.nan
    overruns: int = 0
    missed_sensors: int = 0
    late_sensors: int = 0
    sensor_latency_p99_us: float = math.nan
    ready_s: float = math.nan
    run_dir: str = ""
    figure: str = ""
    fault: str | None = None
    stall: str | None = None  # the daemon's sentence on a stall longer than the driver's watchdog
    extra: dict[str, Any] = field(default_factory=dict)

    def row(self) -> dict[str, Any]:
        return {k: v for k, v in self.__dict__.items() if k != "extra"} | self.extra


def _say(text: str) -> None:
    print(f"demo: {text}", file=sys.stderr, flush=True)


def warm_caches(exp: Experiment, controllers: list[str], plan: MachinePlan, rate_hz: float) -> float:
    """Derive and compile what the daemon loads (kernel, estimator, cycle decision), in this
    process, so that a first run's compiling is not mistaken for a slow start; seconds taken."""
    from .config import config_from_mapping
    from .runtime.loop import ControlLoop

    t0 = time.monotonic()
    for name in controllers:
        sections = _daemon_sections(exp, name, plan, rate_hz)
        sections.pop("realtime")
        ControlLoop(config_from_mapping(sections), link=None)
    return time.monotonic() - t0


def _rig_doc(exp: Experiment, transport: str, driver: str = "python") -> dict[str, Any]:
    initial = exp.initial if isinstance(exp.initial, str) else dict(exp.initial)
    doc: dict[str, Any] = {
        "rig": {"plant": exp.plant, "initial": initial, "hold": "until_driven", "driver": driver},
        "scenario": [dict(event) for event in exp.scenario],
    }
    if exp.scenario:
        doc["rig"]["scenario_clock"] = exp.scenario_clock
    doc["transport"] = {"kind": "serial"} if transport == "serial" else {"kind": "can", "interface": "udp_multicast"}
    return doc


def _daemon_sections(exp: Experiment, controller: str, plan: MachinePlan, rate_hz: float) -> dict[str, dict]:
    sections = plan.loop_sections()
    sections["loop"]["rate_hz"] = rate_hz
    return {**sections, "rig": {"plant": exp.plant}, "controller": {"gains": controller, "force_limit_n": 6.0},
            "reference": dict(exp.reference), "safety": dict(exp.safety),
            "swingup": {"gains": "tuned"} if exp.start_command == "swingup" else {},
            # a VM stalls for ~100 ms now and then (MEASURED.md): the driver's longest
            # watchdog rides through the shorter stalls; the loop's checks still run
            "daemon": {"driver_watchdog_ms": 60.0}}


def run_one(exp: Experiment, controller: str, workdir: Path, plan: MachinePlan, *, transport: str,
            rate_hz: float, pause_s: float = 1.0, driver: str = "python") -> RunResult:
    """The experiment with one controller: rig + daemon processes, arm, pause, start, run, stop."""
    result = RunResult(controller)
    workdir.mkdir(parents=True, exist_ok=True)
    netns = transport == "udp_multicast"
    total = exp.duration_s + 30.0
    rig = RigProcess(workdir, _rig_doc(exp, transport, driver), duration_s=total + 60, netns=netns, args=plan.rig_args())
    daemon = None
    try:
        info = rig.wait_ready()
        config = daemon_config(workdir, info, _daemon_sections(exp, controller, plan, rate_hz))
        daemon = DaemonProcess(workdir, config, "--json", netns_pid=info.get("netns_pid"))
        result.ready_s = daemon.wait_ready()
        _say(f"{controller}: daemon ready in {result.ready_s:.2f} s; arm")
        sock = str(socket_path(workdir, "rig.sock"))
        from .runtime.ctl import send_command

        _check(send_command(sock, "arm"), "arm")
        time.sleep(pause_s)  # at human speed: the hand still holds the pendulum
        _check(send_command(sock, exp.start_command), exp.start_command)
        if exp.release_at_start:
            rig.release()
        if exp.start_command == "swingup":
            _say(f"{controller}: swingup; waiting for the catch")
            _wait_for_catch(sock, controller)
        _say(f"{controller}: {exp.start_command}; running {exp.duration_s:g} s")
        t_start = time.monotonic()
        next_report = t_start + 5.0
        while time.monotonic() - t_start < exp.duration_s + 0.5:
            if daemon.proc.poll() is not None:
                break
            if time.monotonic() >= next_report:
                status = send_command(sock, "status")
                _say(f"{controller}: {time.monotonic() - t_start:4.0f} s  {status.get('mode')}"
                     + (f" ({status['fault']['reason']})" if status.get("fault") else "")
                     + (f"; {stall_text(status)}" if stall_text(status) else ""))
                if status.get("mode") == "FAULT":
                    break
                next_report += 5.0
            time.sleep(0.1)
        daemon.signal()
        rc, stdout, stderr = daemon.wait()
    except HarnessError as exc:
        result.verdict = f"did not run: {exc}"
        if daemon is not None:
            daemon.signal()
            daemon.wait()
        rig.stop()
        return result
    rig.stop()
    summary = daemon.summary(stdout) if stdout.strip().startswith("{") else {}
    if rc not in (0, 1) or not summary:
        result.verdict = f"the daemon exited with {rc}: {stderr.strip().splitlines()[-1] if stderr.strip() else ''}"
        return result
    _judge(exp, result, summary, rig, rate_hz)
    return result


def _wait_for_catch(sock: str, controller: str, budget_s: float = 60.0) -> None:
    """Until the daemon leaves SWINGING (caught, or a fault: the run goes on to be judged)."""
    from .runtime.ctl import send_command

    end = time.monotonic() + budget_s
    while time.monotonic() < end:
        status = send_command(sock, "status")
        if status.get("mode") != "SWINGING":
            _say(f"{controller}: {status.get('mode')}"
                 + (f" ({status['fault']['reason']})" if status.get("fault") else ""))
            return
        time.sleep(0.2)


def _since_catch(log: dict[str, np.ndarray], truth: dict[str, np.ndarray],
                 rate_hz: float) -> tuple[np.ndarray, np.ndarray, bool]:
    """Time since the catch of each telemetry row and of each SYNC of the rig's truth (row k
    of the truth is SYNC(k) when the rig saw every SYNC); False if never caught."""
    running = log["mode"] == 3
    if not running.any():
        return (log["cycle"] - log["cycle"][0]) / rate_hz, truth["sync_t"] - truth["sync_t"][0], False
    row = int(np.flatnonzero(running)[0])
    k = int(log["cycle"][row])
    rows = np.flatnonzero(truth["sync_cycle"] == k % 65536)
    at = float(truth["sync_t"][rows[np.argmin(np.abs(rows - k))]]) if len(rows) else float(truth["release_t"])
    deadline = log.get("deadline_ns")
    if deadline is not None and len(deadline) > 1 and np.all(np.diff(deadline) > 0):
        # one arming: each row at its deadline (a skipped deadline is a period with no row)
        t_log = (deadline - deadline[row]) * 1e-9
    else:
        t_log = (log["cycle"] - k) / rate_hz
    return t_log, truth["sync_t"] - at, True


def _check(reply: dict[str, Any], what: str) -> None:
    if not reply.get("ok"):
        raise HarnessError(f"{what} refused: {reply.get('error')}")


def _judge(exp: Experiment, result: RunResult, summary: dict[str, Any], rig: RigProcess, rate_hz: float) -> None:
    from .runtime.telemetry import load

    counters = summary.get("counters", {})
    result.overruns = int(counters.get("overruns", 0))
    result.missed_sensors = int(counters.get("sensors_missing", 0))
    result.late_sensors = int(counters.get("sensors_late", 0))
    result.run_dir = summary.get("run_dir") or ""
    fault = summary.get("fault")
    result.fault = None if fault is None else fault["reason"]
    result.stall = stall_text(summary)
    try:
        log = load(summary["files"]["npz"])
        truth, _ = rig.truth()
    except (KeyError, OSError) as exc:
        result.verdict = f"no telemetry: {exc}"
        return
    running = log["mode"] == 3
    lat = log["sensor_latency_us"][np.isfinite(log["sensor_latency_us"])]
    result.sensor_latency_p99_us = float(np.percentile(lat, 99)) if len(lat) else math.nan
    t_log, t, caught = _since_catch(log, truth, rate_hz)
    if not caught:
        result.verdict = "never caught" + (f": {result.fault}" if result.fault else "") + _stall_hint(result)
        return
    first = int(np.flatnonzero(running)[0])
    catching = np.flatnonzero((log["mode"] == 2) | (log["mode"] == 7))  # CATCHING, SWINGING
    started = int(catching[0]) if len(catching) else first
    result.caught_s = float((log["cycle"][first] - log["cycle"][started]) / rate_hz)  # from `start`
    theta = _from_upright(truth["sync_x"][:, 1])
    steady = (t >= exp.settle_window[0]) & (t < exp.settle_window[1])
    after = (t >= exp.impulse_s) & (t < exp.impulse_s + 4.0)
    result.rms_theta = float(np.sqrt(np.mean(theta[steady] ** 2))) if steady.any() else math.nan
    result.peak_theta_after_impulse = float(np.max(np.abs(theta[after]))) if after.any() else math.nan
    figures = run_figures(exp, t_log[running], {k: log[k][running] for k in ("est_x", "est_theta", "ref", "force_cmd")})
    result.extra["step_settling_each_s"] = figures.pop("step_settling_each_s")
    for name, value in figures.items():
        setattr(result, name, value)
    ran_s = float(t_log[running][-1]) if running.any() else 0.0
    window = float(exp.safety.get("angle_window_rad", 0.6))
    upright = bool(np.all(np.abs(theta[t >= 0]) < window)) if (t >= 0).any() else False
    result.balanced = result.fault is None and ran_s >= exp.duration_s - 0.5 and upright
    result.extra["log"], result.extra["truth"] = summary["files"]["npz"], str(rig.truth_path)
    if result.balanced:
        result.verdict = "balanced to the end"
    elif result.fault:
        result.verdict = f"FAULT: {result.fault}" + _stall_hint(result) + _timing_hint(result)
    else:
        result.verdict = f"stopped after {ran_s:.1f} s of {exp.duration_s:g} s" + _stall_hint(result) \
            + _timing_hint(result)


def _from_upright(theta: np.ndarray) -> np.ndarray:
    """The rig's unwrapped angle less the whole turns it ends on (a swing-up may catch the
    pendulum a turn from where it started)."""
    if not len(theta):
        return theta
    return theta - 2.0 * math.pi * round(float(theta[-1]) / (2.0 * math.pi))


def _estimate_beside_truth(t_log: np.ndarray, est: np.ndarray, t: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """The loop's angle estimate moved by whole turns onto the rig's truth, row by row (the
    loop counts the angle from upright again at a catch from the swing; its first count
    is read within half a turn of zero)."""
    if not len(t) or not len(t_log):
        return est
    near = np.interp(t_log, t, truth)
    return est + 2.0 * math.pi * np.round((near - est) / (2.0 * math.pi))


# "Settled" in the demo's figures: the report's convergence tolerance on positions and angles.
SETTLED_M = 0.01
SETTLED_RAD = 0.01


def settling_time(t: np.ndarray, error: np.ndarray, start: float, end: float, tol: float) -> float:
    """Seconds from ``start`` until ``|error|`` is below ``tol`` and stays there up to ``end``
    (the samples with start <= t < end); NaN when the samples stop more than 0.1 s before
    ``end`` (the run ended first: "stays" is unknown) or the error is not below ``tol`` by
    the last one (never settled)."""
    inside = (t >= start) & (t < end)
    if not inside.any() or t[inside][-1] < end - 0.1:
        return math.nan
    above = np.flatnonzero(np.abs(error[inside]) >= tol)
    if len(above) == 0:
        return 0.0
    if above[-1] == np.count_nonzero(inside) - 1:
        return math.nan
    return float(t[inside][above[-1] + 1] - start)


def _rms(values: np.ndarray) -> float:
    return float(np.sqrt(np.mean(values ** 2))) if len(values) else math.nan


def run_figures(exp: Experiment, t: np.ndarray, log: dict[str, np.ndarray]) -> dict[str, Any]:
    """The figures the daemon's telemetry gives, from its rows while RUNNING: ``t`` is each
    row's time since the catch, ``log`` holds ``est_x``, ``est_theta``, ``ref`` and
    ``force_cmd`` on those rows.

    - ``rms_force``: over the whole experiment; ``rms_force_at_rest``: over the steady
      window before the impulse (what the rest costs the motor, the certificate's figure);
    - ``recovery_s``: from the impulse until the cart is within 1 cm of its reference and
      theta within 0.01 rad, and stays so up to the next event;
    - ``step_settling_s``: from each reference change until the cart is within 1 cm of the
      plateau it moves to, and stays so (the mean over the steps; each in
      ``step_settling_each_s``); NaN if one never settles;
    - ``tracking_rms_m`` / ``tracking_error_m``: the RMS and the largest |x - ref| in the
      last second of each plateau, the worst plateau (the largest is one sample of the
      limit cycle at rest, so it spreads from run to run more than the RMS does)."""
    x_err = log["est_x"] - log["ref"]
    whole = (t >= 0) & (t <= exp.duration_s)
    steady = (t >= exp.settle_window[0]) & (t < exp.settle_window[1])
    recovery_err = np.maximum(np.abs(x_err) / SETTLED_M, np.abs(log["est_theta"]) / SETTLED_RAD)
    steps = []
    for start, end in exp.steps:
        end_of_plateau = (t > end - 1.0) & (t < end - 0.05)
        if not end_of_plateau.any():
            steps.append(math.nan)
            continue
        plateau = float(np.median(log["ref"][end_of_plateau]))
        steps.append(settling_time(t, log["est_x"] - plateau, start, end - 0.05, SETTLED_M))
    rms_errors, largest_errors = [], []
    for switch in exp.tracking_switches:
        window = (t > switch - 1.0) & (t < switch - 0.05)
        if window.any():
            rms_errors.append(_rms(x_err[window]))
            largest_errors.append(float(np.max(np.abs(x_err[window]))))
    return {
        "rms_force": _rms(log["force_cmd"][whole]),
        "rms_force_at_rest": _rms(log["force_cmd"][steady]),
        "recovery_s": settling_time(t, recovery_err, exp.impulse_s, exp.recover_until, 1.0),
        "step_settling_s": float(np.mean(steps)) if steps else math.nan,
        "step_settling_each_s": steps,
        "tracking_rms_m": max(rms_errors) if rms_errors else math.nan,
        "tracking_error_m": max(largest_errors) if largest_errors else math.nan,
    }


def stall_text(reply: dict[str, Any]) -> str | None:
    """The daemon's one sentence on a stall that outlasted the driver's watchdog (the
    ``stall`` key of its status and summary), if it gave one."""
    stall = reply.get("stall")
    return (stall.get("text") or None) if isinstance(stall, dict) else None


def _stall_hint(result: RunResult) -> str:
    return f" ({result.stall})" if result.stall else ""


def _timing_hint(result: RunResult) -> str:
    """Which timing figure explains a failed run, if one does."""
    hints = []
    if result.missed_sensors > 100:
        hints.append(f"{result.missed_sensors} cycles without a SENSOR (SENSOR latency p99 "
                     f"{result.sensor_latency_p99_us:.0f} us)")
    if result.overruns > 20:
        hints.append(f"{result.overruns} overruns")
    return f" ({'; '.join(hints)}: this machine did not hold the loop's timing)" if hints else ""


def _fault_time(t_log: np.ndarray, log: dict[str, np.ndarray]) -> float | None:
    """Seconds (since the catch) of the first FAULT row, else of the last row: a trip the
    loop took between cycles (an e-stop, a lost link) has no FAULT row of its own."""
    rows = np.flatnonzero(log["mode"] == 5) if "mode" in log else np.empty(0, int)
    if len(rows):
        return float(t_log[rows[0]])
    return float(t_log[-1]) if len(t_log) else None


def _mark_experiment(axes, exp: Experiment, fault: str | None, t_log: np.ndarray,
                     log: dict[str, np.ndarray], *, moments_too: bool = True) -> None:
    """The experiment's moments on every panel: the impulse and the start of the
    reference's move (labelled on the top panel), and a FAULT in red with its reason."""
    import textwrap

    moments = []
    for event in exp.scenario if moments_too else ():
        if event.get("kind") == "impulse":
            moments.append((float(event["at_s"]), f"impulse {float(event['delta_rate']):+g} rad/s",
                            "tab:red"))
    ref = exp.reference
    if moments_too and ref.get("kind") in ("square", "step", "smooth") and "start_s" in ref:
        what = {"square": f"square wave +-{ref['amplitude']:g} m starts", "step": f"{ref['amplitude']:g} m step",
                "smooth": f"smooth move of {ref['amplitude']:g} m"}[ref["kind"]]
        moments.append((float(ref["start_s"]), what, "tab:purple"))
    for n, (at, text, colour) in enumerate(moments):
        for ax in axes:
            ax.axvline(at, color=colour, lw=0.7, ls=":")
        axes[0].annotate(text, (at, 1.0 - 0.09 * n), xycoords=("data", "axes fraction"), xytext=(3, -3),
                         textcoords="offset points", fontsize=7.5, color=colour, va="top")
    if fault:
        at = _fault_time(t_log, log)
        if at is not None:
            for ax in axes:
                ax.axvline(at, color="tab:red", lw=1.3)
            right = at > 0.6 * exp.duration_s
            axes[0].annotate("\n".join(textwrap.wrap(f"FAULT at {at:.2f} s: {fault}", 56)), (at, 0.05),
                             xycoords=("data", "axes fraction"), xytext=(-4 if right else 4, 0),
                             textcoords="offset points", fontsize=8, color="tab:red", va="bottom",
                             ha="right" if right else "left",
                             bbox={"boxstyle": "round,pad=0.2", "fc": "white", "ec": "tab:red", "alpha": 0.92})


def figure(exp: Experiment, result: RunResult, truth: dict[str, np.ndarray], log: dict[str, np.ndarray],
           rate_hz: float, out: Path) -> str:
    """Write :func:`run_figure` to ``out``."""
    import matplotlib.pyplot as plt

    fig = run_figure(exp, result, truth, log, rate_hz)
    try:
        fig.savefig(out, dpi=100)
    finally:
        plt.close(fig)
    return str(out)


def run_figure(exp: Experiment, result: RunResult, truth: dict[str, np.ndarray], log: dict[str, np.ndarray],
               rate_hz: float):
    """The book's figures for one run: theta and x of the rig's truth with the loop's
    estimate over them (x against its reference), force, loop timing; the impulse, the
    reference's start and a FAULT (with its reason) marked. The caller closes it."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t_log, t, _ = _since_catch(log, truth, rate_hz)
    before = -_shown_before(exp, t_log, log)
    shown = (t >= before) & (t <= exp.duration_s)
    shown_log = (t_log >= before) & (t_log <= exp.duration_s)
    swing = exp.start_command == "swingup"
    fig, axes = plt.subplots(5 if swing else 4, 1, figsize=(9, 11 if swing else 9), sharex=True)
    for ax, i, name, unit in ((axes[0], 1, "theta", "rad"), (axes[1], 0, "x", "m")):
        rig_truth = _from_upright(truth["sync_x"][:, i]) if name == "theta" else truth["sync_x"][:, i]
        ax.plot(t[shown], rig_truth[shown], lw=2.4, color="tab:cyan", alpha=0.6, label=f"{name} (rig's truth)")
        if f"est_{name}" in log:
            est = log[f"est_{name}"]
            if name == "theta":
                est = _estimate_beside_truth(t_log, est, t, rig_truth)
            ax.plot(t_log[shown_log], est[shown_log], lw=0.6, color="k", label=f"{name} (the loop's estimate)")
        ax.set_ylabel(f"{name} [{unit}]")
    if exp.start_command == "swingup":
        swinging = log["mode"] == 7
        if swinging.any():
            for ax in axes:
                ax.axvspan(float(t_log[swinging][0]), 0.0, color="tab:orange", alpha=0.08, lw=0)
            axes[0].annotate("swinging up", (float(t_log[swinging][0]), 0.98), xycoords=("data", "axes fraction"),
                             xytext=(3, -3), textcoords="offset points", fontsize=7.5, color="tab:orange", va="top")
    axes[1].plot(t_log[shown_log], log["ref"][shown_log], lw=0.8, ls="--", color="tab:purple", label="reference")
    axes[2].plot(t_log[shown_log], log["force_cmd"][shown_log], lw=0.5, label="commanded force")
    axes[2].set_ylabel("F [N]")
    _draw_travel_limits(axes[1], exp)
    if swing:
        _draw_energy(axes[3], exp, t[shown], truth["sync_x"][shown])
    timing = axes[-1]
    timing.plot(t_log[shown_log], log["sync_to_command_us"][shown_log], lw=0.4, label="SYNC -> COMMAND")
    timing.plot(t_log[shown_log], log["lateness_us"][shown_log], lw=0.4, label="wake-up lateness")
    timing.set_yscale("symlog", linthresh=10)
    timing.set_ylabel("[us]")
    timing.set_xlabel("time since the catch [s]")
    _mark_experiment(axes, exp, result.fault, t_log, log)
    for ax in axes:
        ax.grid(True, alpha=0.3)
        ax.legend(loc="upper right", fontsize=7)
    fig.suptitle(f"{exp.plant}, {CONTROLLERS.get(result.controller, result.controller)}: {result.verdict}\n"
                 + _wrapped(exp.book), fontsize=9)
    fig.tight_layout()
    return fig


def _draw_travel_limits(ax, exp: Experiment) -> None:
    """The cart's rail and the soft limit the daemon trips at, dashed (where the plant has a rail)."""
    import plants

    from .config import SafetySection

    rail = plants.get(exp.plant).state_limits.get("x")
    if rail is None:
        return
    soft = float(exp.safety.get("travel_soft_limit", SafetySection().travel_soft_limit))
    for value, colour, label in ((rail, "0.3", "rail"), (soft, "tab:red", "soft limit (trip)")):
        for sign in (1, -1):
            ax.axhline(sign * value, color=colour, lw=0.7, ls="--", label=label if sign > 0 else None)


def _draw_energy(ax, exp: Experiment, t: np.ndarray, states: np.ndarray) -> None:
    """The pendulum's energy about the pivot (zero upright at rest) of the rig's truth, with
    the swing-up's target and the handover's floor (the energy to reach upright)."""
    import plants

    from .controller.swingup import load_swingup, pendulum_energy, pendulum_vector
    from .runtime.swing import swingup_path

    plant = plants.get(exp.plant)
    pendulum = pendulum_vector(plant)
    energy = np.array([pendulum_energy(theta, w, pendulum) for theta, w in zip(states[:, 1], states[:, 3])])
    ax.plot(t, energy, lw=0.8, color="tab:orange", label="pendulum energy E (rig's truth)")
    gains = load_swingup(str(swingup_path("tuned", plant)))
    ax.axhline(gains.energy_target * 2.0 * pendulum[1], color="k", lw=0.7, ls="--", label="the swing's target")
    ax.axhline(0.0, color="tab:green", lw=0.7, ls=":", label="upright at rest (the handover needs E >= 0)")
    ax.set_ylabel("E [J]")


def _shown_before(exp: Experiment, t_log: np.ndarray, log: dict[str, np.ndarray]) -> float:
    """How long before the catch the figures start: the experiment's margin, or from half a
    second before the swing began (its length varies from run to run)."""
    swinging = log["mode"] == 7
    if exp.start_command == "swingup" and swinging.any():
        return max(exp.shown_before_catch_s, 0.5 - float(t_log[swinging][0]))
    return exp.shown_before_catch_s


def _wrapped(text: str, width: int = 110) -> str:
    import textwrap

    return "\n".join(textwrap.wrap(text, width))


def comparison_figure(exp: Experiment, runs: list[tuple[RunResult, dict, dict]], rate_hz: float, out: Path) -> str:
    """Both controllers on the same axes: theta and x of the rig's truth (x against the
    reference), force; the impulse, the reference's start and each run's FAULT marked."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(3, 1, figsize=(9, 7), sharex=True)
    before = -max(_shown_before(exp, *_since_catch(log, truth, rate_hz)[:1], log) for _, truth, log in runs) \
        if runs else 0.0
    for result, truth, log in runs:
        t_log, t, _ = _since_catch(log, truth, rate_hz)
        shown = (t >= before) & (t <= exp.duration_s)
        label = CONTROLLERS.get(result.controller, result.controller)
        axes[0].plot(t[shown], _from_upright(truth["sync_x"][:, 1])[shown], lw=0.8, label=label)
        axes[1].plot(t[shown], truth["sync_x"][shown, 0], lw=0.8, label=label)
        shown_log = (t_log >= before) & (t_log <= exp.duration_s)
        axes[2].plot(t_log[shown_log], log["force_cmd"][shown_log], lw=0.5, label=label)
    if runs:
        result, truth, log = runs[0]
        t_log, _, _ = _since_catch(log, truth, rate_hz)
        shown_log = (t_log >= before) & (t_log <= exp.duration_s)
        axes[1].plot(t_log[shown_log], log["ref"][shown_log], lw=0.8, ls="--", color="k", label="reference")
    for n, (result, truth, log) in enumerate(runs):
        t_log, _, _ = _since_catch(log, truth, rate_hz)
        label = CONTROLLERS.get(result.controller, result.controller)
        _mark_experiment(axes, exp, f"{label}: {result.fault}" if result.fault else None, t_log, log,
                         moments_too=n == 0)
    for ax, unit in zip(axes, ("theta [rad]", "x [m]", "F [N]")):
        ax.set_ylabel(unit)
        ax.grid(True, alpha=0.3)
        ax.legend(loc="upper right", fontsize=7)
    axes[-1].set_xlabel("time since the catch [s] (the rig's truth)")
    fig.suptitle(f"{exp.plant}: the tuned law and the LQR peer on the same experiment\n" + _wrapped(exp.book),
                 fontsize=9)
    fig.tight_layout()
    fig.savefig(out, dpi=100)
    plt.close(fig)
    return str(out)


def _num(value: float, spec: str) -> str:
    """A figure of the table; '-' where the run has none (it ended first, or never settled)."""
    return "-" if math.isnan(value) else format(value, spec)


TABLE_ROWS = (
    ("caught (from start or swingup)", lambda r: "-" if r.caught_s is None else f"at {r.caught_s:.2f} s"),
    ("RMS theta, steady [rad]", lambda r: _num(r.rms_theta, ".2e")),
    ("RMS force at rest [N]", lambda r: _num(r.rms_force_at_rest, ".4f")),
    ("peak |theta| after the impulse [rad]", lambda r: _num(r.peak_theta_after_impulse, ".4f")),
    ("recovered from the impulse [s]", lambda r: _num(r.recovery_s, ".2f")),
    ("step settling, to 1 cm [s]", lambda r: _num(r.step_settling_s, ".2f")),
    ("tracking error, RMS / largest [mm]",
     lambda r: f"{_num(1000 * r.tracking_rms_m, '.1f')} / {_num(1000 * r.tracking_error_m, '.1f')}"),
    ("RMS force, whole run [N]", lambda r: _num(r.rms_force, ".3f")),
    ("overruns", lambda r: str(r.overruns)),
    ("missed SENSORs (late)", lambda r: f"{r.missed_sensors} ({r.late_sensors})"),
    ("SENSOR latency p99 [us]", lambda r: _num(r.sensor_latency_p99_us, ".0f")),
    ("daemon ready [s]", lambda r: _num(r.ready_s, ".2f")),
    ("verdict", lambda r: r.verdict),
)


def format_table(results: list[RunResult]) -> str:
    """The runs side by side."""
    heads = [CONTROLLERS.get(r.controller, r.controller) for r in results]
    width = max(len(name) for name, _ in TABLE_ROWS) + 2
    cols = [max(len(h), *(len(fmt(r)) for _, fmt in TABLE_ROWS)) + 2 for h, r in zip(heads, results)]
    lines = [" " * width + "".join(h.ljust(c) for h, c in zip(heads, cols))]
    for name, fmt in TABLE_ROWS:
        lines.append(name.ljust(width) + "".join(fmt(r).ljust(c) for r, c in zip(results, cols)))
    return "\n".join(line.rstrip() for line in lines)


DRIVERS = ("python", "c")
"""The HIL rig's driver firmware: the Python reference (hil/firmware.py) or the C firmware (docs/firmware.md)."""


def demo_stem(plant: str, start: str = "upright") -> str:
    """The name the demo's files start with: the plant's, "-from-hanging" for the swing-up."""
    return plant if start == "upright" else f"{plant}-from-{start}"


def run_demo(plant: str = "cartpole", controller: str = "both", transport: str = "serial", rate_hz: float = 1000.0,
             out: str | Path = "demo", pause_s: float = 1.0,
             loop_cpu: int | None = None, driver: str = "python",
             start: str = "upright") -> tuple[list[RunResult], dict[str, Any]]:
    """The whole demo: every controller's run, its figures, the table; (results, report).
    ``loop_cpu``: the loop's CPU instead of the plan's choice (the HIL rig's with it).
    A plan refused (every CPU held by another real-time loop) runs nothing: each result
    says why. ``start``: "upright" (the book's experiment) or "hanging" (the swing-up)."""
    from .jsonout import strict_dumps
    from .runtime.telemetry import load

    if driver not in DRIVERS:
        raise ValueError(f"driver {driver!r}: not one of {', '.join(DRIVERS)}")
    if driver == "c":  # built here, once, so that no rig process starts without it (CBuildError: one line)
        from firmware_protocol.c_build import build_library

        build_library()
    if start not in STARTS:
        raise ValueError(f"start {start!r}: not one of {', '.join(STARTS)}")
    if start == "hanging" and plant not in FROM_HANGING:
        raise ValueError(f"--from hanging: only the {', '.join(FROM_HANGING)} swings up, not the {plant}")
    exp = FROM_HANGING[plant] if start == "hanging" else EXPERIMENTS[plant]
    stem = demo_stem(plant, start)
    controllers = list(CONTROLLERS) if controller == "both" else [controller]
    out = Path(out).resolve()  # the processes' configs name absolute paths
    out.mkdir(parents=True, exist_ok=True)
    plan = machine_plan(loop_cpu=loop_cpu)
    _say(f"{plant}: {exp.book}")
    _say(f"placement: {plan.describe()}")
    t0 = time.monotonic()
    if plan.refused:
        results = [RunResult(name, verdict=f"did not run: {plan.refused}") for name in controllers]
        report = {"plant": plant, "start": start, "experiment": exp.book, "placement": plan.describe(), "transport": transport,
                  "rate_hz": rate_hz, "wall_s": 0.0, "compile_s": 0.0, "runs": [r.row() for r in results]}
        (out / f"{stem}-demo.json").write_text(strict_dumps(report, indent=1, default=str))
        return results, report
    compiled = warm_caches(exp, controllers, plan, rate_hz)
    if compiled > 2.0:
        _say(f"compiled the controllers in {compiled:.1f} s (first run only: cached for the next)")
    results, runs = [], []
    for name in controllers:
        work = out / f"{stem}-{name}"
        shutil.rmtree(work, ignore_errors=True)
        _say(f"{name}: starting the HIL rig ({transport}) and the daemon")
        result = run_one(exp, name, work, plan, transport=transport, rate_hz=rate_hz, pause_s=pause_s, driver=driver)
        if "log" in result.extra:
            log = load(result.extra["log"])
            with np.load(result.extra["truth"]) as f:
                truth = {k: f[k] for k in f.files if k != "summary_json"}
            result.figure = figure(exp, result, truth, log, rate_hz, out / f"{stem}-{name}.png")
            runs.append((result, truth, log))
        _say(f"{name}: {result.verdict}")
        results.append(result)
    report = {"plant": plant, "start": start, "experiment": exp.book, "placement": plan.describe(), "transport": transport,
              "driver": driver, "rate_hz": rate_hz, "wall_s": time.monotonic() - t0, "compile_s": compiled,
              "runs": [r.row() for r in results]}
    if len(runs) > 1:
        report["comparison_figure"] = comparison_figure(exp, runs, rate_hz, out / f"{stem}-comparison.png")
    (out / f"{stem}-demo.json").write_text(strict_dumps(report, indent=1, default=str))
    return results, report
