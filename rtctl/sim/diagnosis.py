"""Why a controller fails from an initial condition: the evidence behind "beyond it: ...".

A failed run says only how it ended (not settled, psi near-singular, diverged,
left the state limits). Each of those has a cheaper and a deeper cause, and the
report needs to say which:

* not converged: slow (it settles in a window four times longer) or never;
* psi near-singular: where the trajectory met psi = 0, and whether psi also
  vanishes on the straight segment from the equilibrium to the condition (with
  chi = 0: a static check, weaker evidence than the run, since trajectories
  leave the segment);
* non-finite: the sampling (the continuous-time law converges from the same
  condition, the 1 kHz hold cannot follow its input) or the law itself;
* state limit: which state left its bound, and when.

With encoders (the digital scenario) the first question is whether the same run
with exact states converges: then the measurement is the cause, else the exact
run's diagnosis applies.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from ..controller.kernel import Kernel
from .region import Scenario, outcomes
from .rollout import OUTCOME_CONVERGED, OUTCOME_NAMES, simulate

PATH_SAMPLES = 400
LONGER = 4.0  # the slow-or-never check runs this many times the scenario's window


def _psi_on_path(kernel: Kernel, buf: np.ndarray, x0: np.ndarray) -> float | None:
    """Smallest s in (0, 1] with |det psi(s x0)| under the kernel's bound (chi = 0), or None."""
    if kernel.kind != "backstepping":
        return None
    s = np.linspace(0.0, 1.0, PATH_SAMPLES + 1)[1:]
    det = np.zeros(len(s))
    kernel.module.psi_det_batch(buf, np.outer(s, x0), det)
    bad = (np.abs(det) < buf[kernel.layout.offset("psi_min")]) | ~np.isfinite(det)
    return float(s[np.argmax(bad)]) if bad.any() else None


def _state_text(kernel: Kernel, x: np.ndarray) -> str:
    return ", ".join(f"{name} = {v:.3g}" for name, v in zip(kernel.plant.state_names, x) if abs(v) > 1e-9)


def diagnose(kernel: Kernel, buf: np.ndarray, x0: np.ndarray, scenario: Scenario, failure: str) -> str:
    """One sentence on why the run from ``x0`` ended in ``failure`` (an OUTCOME_NAMES value)."""
    x0 = np.asarray(x0, dtype=float)
    if scenario.estimator is not None:
        # With encoders, first separate the measurement from the law.
        exact = replace(scenario, name="exact", estimator=None, delay_steps=0)
        out = outcomes(kernel, buf, x0[None, :], exact)[0]
        if out[0] == OUTCOME_CONVERGED:
            return (f"the measurement: with exact states and no delay it converges (in {out[1]:.1f} s); the "
                    f"encoders, the filter and the {scenario.delay_steps}-period delay are what it cannot take")
        return "with exact states too, " + diagnose(kernel, buf, x0, exact, OUTCOME_NAMES[int(out[0])])
    run = simulate(kernel, buf, x0, duration_s=scenario.duration_s, rate_hz=scenario.rate_hz,
                   internal_hz=scenario.internal_hz, delay_steps=scenario.delay_steps, estimator=scenario.estimator)
    t_end = float(run.t[-1]) if len(run.t) else 0.0
    if failure == "not converged":
        longer = replace(scenario, duration_s=LONGER * scenario.duration_s)
        out = outcomes(kernel, buf, x0[None, :], longer)[0]
        if out[0] == OUTCOME_CONVERGED:
            return (f"slow rather than unstable: it settles in {out[1]:.1f} s, beyond the "
                    f"{scenario.duration_s:g} s window")
        worst = int(np.argmax(np.abs(run.states[-1]) / np.maximum(scenario.tol, 1e-12)))
        return (f"it does not settle even in {longer.duration_s:g} s; after {scenario.duration_s:g} s "
                f"{kernel.plant.state_names[worst]} is still {run.states[-1, worst]:.3g}")
    if failure == "psi near-singular":
        s = _psi_on_path(kernel, buf, x0)
        where = _state_text(kernel, run.states[-1])
        if s is not None:
            return (f"the trajectory meets psi = 0 at t = {t_end:.3f} s ({where}); psi also vanishes on the "
                    f"straight segment to this condition, at {s:.2f} x it")
        return (f"the trajectory meets psi = 0 at t = {t_end:.3f} s ({where}); psi is regular on the straight "
                f"segment to this condition")
    if failure == "non-finite":
        signal = run.u if kernel.kind == "backstepping" else run.tau  # the LQR kernel writes no u
        peak_u = float(np.nanmax(np.abs(signal))) if len(signal) else float("nan")
        if kernel.kind == "backstepping":
            cont = simulate(kernel, buf, x0, duration_s=scenario.duration_s, rate_hz=scenario.rate_hz,
                            internal_hz=max(scenario.internal_hz, 20_000.0), mode="continuous")
            full = len(cont.t) >= int(round(scenario.duration_s * scenario.rate_hz))
            settled = full and np.all(np.isfinite(cont.states[-1])) and np.all(np.abs(cont.states[-1]) <= scenario.tol)
            if settled:
                return (f"the sampling: the continuous-time law converges from here, but its input (|u| up to "
                        f"{peak_u:.3g}) changes too fast for a {1e3 / scenario.rate_hz:g} ms hold, which diverges "
                        f"at t = {t_end:.3f} s")
            return f"the law itself diverges (in continuous time too); |u| reached {peak_u:.3g} at 1 kHz"
        return f"the linear feedback diverges at t = {t_end:.3f} s (|u| up to {peak_u:.3g})"
    if failure == "state limit":
        over = np.abs(run.states) > scenario.state_bound
        if over.any():
            k, i = np.unravel_index(np.argmax(over), over.shape)
            return (f"{kernel.plant.state_names[i]} leaves its limit +-{scenario.state_bound[i]:g} at "
                    f"t = {run.t[k]:.3f} s")
        return f"a state leaves its limit at t = {t_end:.3f} s"
    return failure
