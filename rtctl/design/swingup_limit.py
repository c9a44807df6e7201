"""The physical limit of swing-up: the minimum time in which ANY admissible input history
brings the cart-pole from hanging at rest to upright at rest.

This is the yardstick a swing-up controller is judged against. For a horizon ``T`` the
catch limit's program (:mod:`rtctl.design.limit`: Radau collocation, IPOPT, the largest
scaled terminal error minimised) asks for a force within the clamp that keeps the cart
within the travel limit, the pendulum free to turn any number of times, and ends at the
upright equilibrium at ``T``. ``T`` counts as feasible when the program reaches the target
within ``TERMINAL_TOL`` *and* the plan is re-simulated on the plant's own compiled
right-hand side: the plan's inputs with a time-varying LQR tracking the plan (the catch
limit's fixed upright gain destabilises the hanging half of a swing), then the upright
LQR holding the end; the run must keep |F| and |x| within the physical limits and end
within the tolerance. The minimum is bisected on ``T``.

The feasible end of the bracket is witnessed (an upper bound on the true minimum, up to
the re-simulation's tolerance). The infeasible end is the program's word only: IPOPT
finds local optima and the input is piecewise constant on the intervals, so the true
minimum may lie a little below it. Each horizon is tried from the nearest feasible
solution found so far and from the program's own initial guess. Swinging to
``theta = 2 pi`` is the mirror image (x -> -x, theta -> 2 pi - theta) of swinging to
``theta = 0``, so the program's target ``theta = 0`` covers both directions.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import math
import sys
import time
from dataclasses import dataclass
from typing import Callable, Sequence

import numpy as np

from plants.base import Plant

from .limit import FORMULATION, MARGIN, TERMINAL_TOL, LimitPoint, LimitProblem, LimitSolver, _kept

SEARCH_VERSION = "swingup-bisect-tvlqr-v1"  # part of the cache key
# Bryson scales of the tracking LQR (m, rad, m/s, rad/s): tight enough to hold the plan.
TRACKING_SCALES = (0.02, 0.02, 0.2, 0.2)


@dataclass(frozen=True)
class HorizonStep:
    horizon_s: float
    feasible: bool
    note: str


@dataclass(frozen=True)
class HorizonSearch:
    """The bisection's answer on any :class:`LimitProblem` family ``build(T)``."""

    infeasible_s: float | None   # the largest horizon found infeasible (None: none tried was)
    feasible_s: float | None     # the smallest horizon found feasible (None: none was)
    point: LimitPoint | None     # the feasible horizon's plan
    steps: tuple[HorizonStep, ...]
    solves: int

    @property
    def width_s(self) -> float:
        if self.infeasible_s is None or self.feasible_s is None:
            return math.inf
        return self.feasible_s - self.infeasible_s


def min_horizon(build: Callable[[float], LimitProblem], x0: np.ndarray, *, lo_s: float, hi_s: float,
                tol_s: float, max_s: float | None = None, max_iter: int = 1000,
                progress: Callable[[str], None] | None = None) -> HorizonSearch:
    """The minimum horizon in which ``build(T)`` is feasible from ``x0``, bracketed to ``tol_s``.

    ``hi_s`` is grown by half until feasible (up to ``max_s``, default 4 * hi_s) and ``lo_s``
    halved until infeasible; then the bracket is bisected. ``progress`` is called once a
    horizon with it and its verdict."""
    x0 = np.asarray(x0, dtype=float)
    max_s = 4.0 * hi_s if max_s is None else max_s
    steps: list[HorizonStep] = []
    feasible_warm: dict[float, np.ndarray] = {}
    points: dict[float, LimitPoint] = {}
    solves = 0

    def verdict(T: float) -> bool:
        nonlocal solves
        solver = LimitSolver(build(T), max_iter=max_iter)
        starts: list[np.ndarray | None] = []
        if feasible_warm:
            nearest = min(feasible_warm, key=lambda t: abs(t - T))
            starts.append(feasible_warm[nearest])
        starts.append(None)
        pt = LimitPoint(False, math.inf, False, "no input history found")
        for warm in starts:
            pt, w = solver.point(x0, warm)
            solves += 1
            if pt.feasible:
                feasible_warm[T] = w
                points[T] = pt
                break
        steps.append(HorizonStep(T, pt.feasible, pt.note))
        if progress:
            progress(f"T = {T:.4g} s: {'feasible' if pt.feasible else 'infeasible'} ({pt.note})")
        return pt.feasible

    hi = float(hi_s)
    lo: float | None = None  # the largest horizon known infeasible
    while not verdict(hi):
        lo = hi
        if hi >= max_s:
            return HorizonSearch(lo, None, None, tuple(steps), solves)
        hi = min(1.5 * hi, max_s)
    if lo is None:
        trial = float(lo_s) if lo_s < hi else 0.5 * hi
        while verdict(trial):
            hi, trial = trial, 0.5 * trial
            if trial < 1e-3:
                return HorizonSearch(None, hi, points[hi], tuple(steps), solves)
        lo = trial
    while hi - lo > tol_s:
        mid = 0.5 * (lo + hi)
        if verdict(mid):
            hi = mid
        else:
            lo = mid
    return HorizonSearch(lo, hi, points[hi], tuple(steps), solves)


# -- the cart-pole from hanging ----------------------------------------------------------
@dataclass(frozen=True)
class SwingupLimitSettings:
    plant: str
    force_limit_n: float
    travel_limit_m: float
    intervals: int
    tol_s: float
    lo_s: float
    hi_s: float
    rate_hz: float


@dataclass(frozen=True)
class SwingupLimit:
    """The minimum swing-up time's bracket and the re-simulated witness of its feasible end."""

    infeasible_s: float | None    # the largest horizon found infeasible
    feasible_s: float | None      # the smallest horizon found feasible (re-simulated)
    time_s: np.ndarray            # the witness: times (s) of the re-simulation over the horizon
    states: np.ndarray            # len(time_s) x 4: x, theta, x_dot, theta_dot
    force_n: np.ndarray           # the force applied from each time on (len(time_s), last repeated)
    peak_force_n: float
    peak_travel_m: float
    solves: int
    steps: tuple[HorizonStep, ...]
    settings: SwingupLimitSettings
    seconds: float                # the computation's wall-clock time (when it was computed)
    from_cache: bool = False

    def as_dict(self) -> dict:
        return {"infeasible_s": self.infeasible_s, "feasible_s": self.feasible_s,
                "time_s": self.time_s.tolist(), "states": self.states.tolist(), "force_n": self.force_n.tolist(),
                "peak_force_n": self.peak_force_n, "peak_travel_m": self.peak_travel_m, "solves": self.solves,
                "steps": [dataclasses.asdict(s) for s in self.steps], "settings": dataclasses.asdict(self.settings),
                "seconds": self.seconds}

    @staticmethod
    def from_dict(d: dict, from_cache: bool) -> "SwingupLimit":
        return SwingupLimit(d["infeasible_s"], d["feasible_s"], np.array(d["time_s"], dtype=float),
                            np.array(d["states"], dtype=float).reshape(-1, 4), np.array(d["force_n"], dtype=float),
                            _number(d["peak_force_n"]), _number(d["peak_travel_m"]), int(d["solves"]),
                            tuple(HorizonStep(**s) for s in d["steps"]), SwingupLimitSettings(**d["settings"]),
                            float(d["seconds"]), from_cache)


def _number(v) -> float:
    return math.nan if v is None else float(v)  # strict JSON keeps NaN as null


class PlanTracker:
    """Re-simulation of a swing-up plan on the plant's compiled RHS: the plan's inputs with a
    time-varying LQR around it (gains by the backward Riccati recursion along the plan's
    linearisation at the replay rate, ending on the upright LQR's Riccati solution), then the
    upright LQR for ``hold_s``. :mod:`rtctl.design.swingup_track` uses its reference and gains."""

    def __init__(self, plant: Plant, *, force_limit_n: float, travel_limit_m: float, rate_hz: float,
                 hold_s: float = 3.0, scales: Sequence[float] = TRACKING_SCALES) -> None:
        import casadi as ca
        import scipy.linalg

        from plants.numeric import compiled_plant

        from ..controller.linear import linearise
        from ..sim.region import default_tolerance
        from .limit import _casadi_dynamics

        self.plant, self.cp = plant, compiled_plant(plant)
        self.P = self.cp.params()
        self.nx = 2 * plant.n
        self.u_max = float(force_limit_n)
        self.x_max = np.array([travel_limit_m, np.inf, np.inf, np.inf])
        self.dt = 1.0 / rate_hz
        self.hold = int(round(hold_s * rate_hz))
        self.tol = default_tolerance(plant)
        xs, us = ca.SX.sym("x", self.nx), ca.SX.sym("u", 1)
        f = _casadi_dynamics(plant)(xs, us)
        self._jac = ca.Function("linearisation", [xs, us], [ca.jacobian(f, xs), ca.jacobian(f, us)])
        self.Q = np.diag(1.0 / np.asarray(scales, dtype=float) ** 2) * self.dt
        self.R = np.array([[1.0 / self.u_max**2]]) * self.dt
        lin = linearise(plant)
        Ad = np.eye(self.nx) + np.asarray(lin.A) * self.dt
        Bd = np.asarray(lin.B).reshape(self.nx, 1) * self.dt
        self.P_end = scipy.linalg.solve_discrete_are(Ad, Bd, self.Q, self.R)
        self.K_end = np.linalg.solve(self.R + Bd.T @ self.P_end @ Bd, Bd.T @ self.P_end @ Ad)
        self.tau_eq = np.asarray(lin.tau_eq, dtype=float)

    def reference(self, horizon_s: float, u: np.ndarray, xplan: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The plan at the replay rate: each interval integrated on the compiled RHS from the
        plan's own state at its start (states at every step, the input of every step)."""
        N = len(u)
        steps = max(1, int(round(horizon_s / N / self.dt)))
        h = horizon_s / N / steps
        X = np.zeros((N * steps + 1, self.nx))
        U = np.zeros(N * steps)
        work = self.cp.work()
        tau = np.zeros(1)
        for k in range(N):
            x = xplan[k].astype(float).copy()
            tau[0] = u[k][0]
            for s in range(steps):
                X[k * steps + s] = x
                U[k * steps + s] = tau[0]
                for _ in range(5):
                    self.cp.rk4_step(x, tau, self.P, h / 5, work)
        X[-1] = xplan[-1]
        return X, U

    def sample(self, horizon_s: float, u: np.ndarray, xplan: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
        """The plan at the times ``k dt`` (``horizon_s`` a whole number of steps): the state of
        each time integrated on the compiled RHS from the plan's own state at the start of its
        interval, the input of each step ((n + 1) x nx states with the plan's end, n inputs)."""
        N = len(u)
        n = int(round(horizon_s / dt))
        if abs(n * dt - horizon_s) > 1e-9 * max(1.0, horizon_s):
            raise ValueError(f"the horizon {horizon_s!r} s is not a whole number of {dt!r} s steps")
        h_int = horizon_s / N
        X = np.zeros((n + 1, self.nx))
        U = np.zeros(n)
        work = self.cp.work()
        tau = np.zeros(1)
        x = np.zeros(self.nx)
        t_x, interval = 0.0, -1
        for k in range(n):
            t = k * dt
            i = min(int((t + 1e-12) / h_int), N - 1)
            if i != interval:  # a new interval: restart from the plan's state at its start
                interval, x, t_x = i, xplan[i].astype(float).copy(), i * h_int
                tau[0] = u[i][0]
            if t > t_x:
                sub = max(1, int(math.ceil((t - t_x) / dt * 5 - 1e-9)))
                for _ in range(sub):
                    self.cp.rk4_step(x, tau, self.P, (t - t_x) / sub, work)
                t_x = t
            X[k] = x
            U[k] = tau[0]
        X[n] = xplan[-1]
        return X, U

    def gains(self, X: np.ndarray, U: np.ndarray, h: float) -> np.ndarray:
        """The time-varying LQR's gains (n x nx) along the states ``X`` ((n + 1) x nx) and
        inputs ``U`` (n) sampled every ``h``: the backward Riccati recursion on the Euler
        discretisation of the linearisation, from the upright LQR's solution at the end."""
        n = len(U)
        A, B = self._jac.map(n)(X[:-1].T, U.reshape(1, -1))
        A = np.array(A).reshape(self.nx, n, self.nx).transpose(1, 0, 2)  # casadi's map: blocks side by side
        B = np.array(B).T
        K = np.zeros((n, self.nx))
        Pk = self.P_end
        eye = np.eye(self.nx)
        Q, R = self.Q * (h / self.dt), self.R * (h / self.dt)
        for i in range(n - 1, -1, -1):
            Ad = eye + A[i] * h
            Bd = B[i].reshape(-1, 1) * h
            BtP = Bd.T @ Pk
            Ki = np.linalg.solve(R + BtP @ Bd, BtP @ Ad)
            Pk = Q + Ad.T @ Pk @ (Ad - Bd @ Ki)
            Pk = 0.5 * (Pk + Pk.T)
            K[i] = Ki[0]
        return K

    def replay(self, x0: np.ndarray, horizon_s: float, u: np.ndarray, xplan: np.ndarray):
        """(ok, final scaled error, note, times, states, forces) of the re-simulated plan."""
        X, U = self.reference(horizon_s, u, xplan)
        n = len(U)
        h = horizon_s / n
        K = self.gains(X, U, h)
        work = self.cp.work()
        x = np.asarray(x0, dtype=float).copy()
        tau = np.zeros(1)
        states = np.zeros((n + 1, self.nx))
        forces = np.zeros(n + 1)
        for i in range(n):
            states[i] = x
            tau[0] = np.clip(U[i] - K[i] @ (x - X[i]), -self.u_max, self.u_max)
            forces[i] = tau[0]
            for _ in range(5):
                self.cp.rk4_step(x, tau, self.P, h / 5, work)
            if np.any(np.abs(x) > self.x_max) or not np.all(np.isfinite(x)):
                return False, math.inf, f"the replay leaves the limits at t = {(i + 1) * h:.2f} s", None, None, None
        states[n] = x
        forces[n] = forces[n - 1]
        for _ in range(self.hold):
            tau[:] = np.clip(self.tau_eq - self.K_end @ x, -self.u_max, self.u_max)
            for _ in range(5):
                self.cp.rk4_step(x, tau, self.P, self.dt / 5, work)
            if np.any(np.abs(x) > self.x_max) or not np.all(np.isfinite(x)):
                return False, math.inf, "the replay leaves the limits while the LQR holds the end", None, None, None
        err = float(np.max(np.abs(x) / self.tol))
        ok = err <= 1.0
        note = "re-simulated" if ok else f"the replay ends {err:.2g} x the tolerance away"
        return ok, err, note, np.arange(n + 1) * h, states, forces


def _cache_key(plant: Plant, settings: SwingupLimitSettings) -> str:
    from plants.numeric import plant_module_key

    text = repr((plant.name, plant_module_key(plant), tuple(plant.param_vector()), dataclasses.astuple(settings),
                 FORMULATION, MARGIN, TERMINAL_TOL, SEARCH_VERSION, TRACKING_SCALES))
    return hashlib.sha256(text.encode()).hexdigest()[:20]


def default_horizons(plant: Plant) -> tuple[float, float]:
    """The bracket the bisection starts from (s): a cart on its rail takes several swings
    (2 to 6 s on the 6 N cart-pole); an arm that may turn swings up in about one and a half
    (0.5 to 4 s)."""
    return (2.0, 6.0) if plant.state_limits else (0.5, 4.0)


def default_travel(plant: Plant) -> float:
    """The actuated coordinate's travel limit while swinging, unless told: the cart-pole rig
    config's 0.42 m soft limit, an arm's half a turn either way (its cables)."""
    return 0.42 if plant.state_limits else math.pi


def swingup_min_time(plant: Plant, *, force_limit_n: float, travel_limit_m: float, intervals: int = 60,
                     tol_s: float = 0.05, lo_s: float | None = None, hi_s: float | None = None,
                     rate_hz: float = 1000.0,
                     progress: Callable[[str], None] | None = None, use_cache: bool = True) -> SwingupLimit:
    """The minimum time from hanging at rest (theta = pi) to upright at rest at the actuated
    coordinate's zero with |input| <= ``force_limit_n`` and |q_actuated| <= ``travel_limit_m``,
    bracketed to ``tol_s`` by bisection from ``lo_s``, ``hi_s`` (:func:`default_horizons`;
    ``intervals`` piecewise-constant inputs over each horizon); kept on disk."""
    from .limit import plant_problem

    lo_s, hi_s = (v if v is not None else d for v, d in zip((lo_s, hi_s), default_horizons(plant)))

    if plant.n != 2 or plant.actuated_index != (0,) or len(plant.input_names) != 1 or not plant.hanging:
        raise ValueError(f"{plant.name}: the swing-up limit is for one actuated coordinate and then a pendulum "
                         f"that hangs (a cart or an arm, one input)")
    settings = SwingupLimitSettings(plant.name, float(force_limit_n), float(travel_limit_m), int(intervals), float(tol_s),
                               float(lo_s), float(hi_s), float(rate_hz))
    computed = {"yes": False}

    def compute() -> dict:
        computed["yes"] = True
        t0 = time.perf_counter()
        tracker = PlanTracker(plant, force_limit_n=force_limit_n, travel_limit_m=travel_limit_m, rate_hz=rate_hz)
        bound = np.array([travel_limit_m, np.inf, np.inf, np.inf])
        x0 = np.array([float(plant.hanging.get(name, 0.0)) for name in plant.state_names])

        def build(T: float) -> LimitProblem:
            pr = plant_problem(plant, input_limit=(force_limit_n,), state_bound=bound, horizon_s=T,
                               intervals=intervals, rate_hz=rate_hz)

            def resimulate(x0_: np.ndarray, u: np.ndarray, xplan: np.ndarray) -> tuple[bool, float, str]:
                ok, err, note, *_ = tracker.replay(x0_, T, u, xplan)
                return ok, err, note

            return dataclasses.replace(pr, resimulate=resimulate)

        search = min_horizon(build, x0, lo_s=lo_s, hi_s=hi_s, tol_s=tol_s, progress=progress)
        t, X, F = np.zeros(0), np.zeros((0, 4)), np.zeros(0)
        peaks = (math.nan, math.nan)
        if search.point is not None:
            _, _, _, t, X, F = tracker.replay(x0, search.feasible_s, search.point.u, search.point.x)
            peaks = (float(np.max(np.abs(F))), float(np.max(np.abs(X[:, 0]))))  # of the whole re-simulation
            every = max(1, int(round(0.005 * rate_hz)))  # the witness kept at 5 ms, and its end
            keep = np.unique(np.append(np.arange(0, len(t), every), len(t) - 1))
            t, X, F = t[keep], X[keep], F[keep]
        result = SwingupLimit(search.infeasible_s, search.feasible_s, t, X, F, peaks[0], peaks[1], search.solves,
                              search.steps, settings, time.perf_counter() - t0)
        return result.as_dict()

    if not use_cache:
        return SwingupLimit.from_dict(compute(), False)
    data = _kept(_cache_key(plant, settings), "swingup", compute)
    return SwingupLimit.from_dict(data, not computed["yes"])


# -- command line ------------------------------------------------------------------------
def plot(result: SwingupLimit, path: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    s = result.settings
    t = result.time_s
    fig, axes = plt.subplots(3, 1, sharex=True, figsize=(8, 7))
    axes[0].plot(t, result.states[:, 0], color="C0")
    for sign in (1, -1):
        axes[0].axhline(sign * s.travel_limit_m, color="k", ls="--", lw=0.8)
        axes[2].axhline(sign * s.force_limit_n, color="k", ls="--", lw=0.8)
    import plants

    plant = plants.get(s.plant)
    q_unit, u_unit = plant.state_units.get(plant.q_names[0], "rad"), plant.input_units[0]
    axes[0].set_ylabel(f"{plant.q_names[0]} ({q_unit})")
    axes[1].plot(t, np.degrees(result.states[:, 1]), color="C1")
    axes[1].axhline(0.0, color="k", ls=":", lw=0.8)
    axes[1].set_ylabel("theta (deg, 0 upright)")
    axes[2].step(t, result.force_n, where="post", color="C2")
    axes[2].set_ylabel(f"{plant.input_names[0]} ({u_unit})")
    axes[2].set_xlabel("t (s)")
    lo = "-" if result.infeasible_s is None else f"{result.infeasible_s:.3g}"
    axes[0].set_title(f"{s.plant} swing-up, minimum time in ({lo}, {result.feasible_s:.3g}] s: "
                      f"the witness at {result.feasible_s:.3g} s\n|{plant.input_names[0]}| <= {s.force_limit_n:g} "
                      f"{u_unit}, |{plant.q_names[0]}| <= {s.travel_limit_m:.3g} {q_unit} (dashed), {s.intervals} "
                      f"intervals, re-simulated")
    for ax in axes:
        ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m rtctl.design.swingup_limit",
                                 description="The minimum time in which any admissible input history swings the "
                                             "pendulum from hanging at rest to upright at rest (bisection on the "
                                             "horizon of the catch limit's trajectory optimisation, every feasible "
                                             "horizon re-simulated on the compiled plant). Kept in the rtctl cache.")
    ap.add_argument("--plant", default="cartpole", choices=("cartpole", "furuta"),
                    help="the cart-pole (default) or the Furuta pendulum")
    ap.add_argument("--travel", type=float, default=None,
                    help="travel limit of the actuated coordinate: the cart's |x| in m (default 0.42, the rig's "
                         "safety.travel_soft_limit), the Furuta arm's |phi| in rad (default pi: half a turn)")
    ap.add_argument("--force", type=float, default=None, help="input clamp (default the plant's: 6 N, 1 N m)")
    ap.add_argument("--lo", type=float, default=None, help="shortest horizon tried in s (default 2 s, the Furuta 0.5)")
    ap.add_argument("--hi", type=float, default=None, help="longest horizon tried in s (default 6 s, the Furuta 4)")
    ap.add_argument("--intervals", type=int, default=60, help="piecewise-constant input intervals per horizon "
                                                              "(default 60)")
    ap.add_argument("--tol", type=float, default=0.05, help="bisection tolerance on the time in s (default 0.05)")
    ap.add_argument("--plot", metavar="PATH", help="write a figure of x, theta and F of the witness (PNG)")
    ap.add_argument("--no-cache", action="store_true", help="compute again even if the answer is cached")
    args = ap.parse_args(argv)

    import plants

    plant = plants.get(args.plant)
    force = args.force if args.force is not None else float(plant.input_limit[0])
    travel = args.travel if args.travel is not None else default_travel(plant)
    lo, hi = args.lo, args.hi
    args.travel = travel
    t0 = time.perf_counter()
    r = swingup_min_time(plant, force_limit_n=force, travel_limit_m=travel, intervals=args.intervals,
                         tol_s=args.tol, lo_s=lo, hi_s=hi,
                         progress=lambda line: print("  " + line, file=sys.stderr, flush=True),
                         use_cache=not args.no_cache)
    took = time.perf_counter() - t0
    if r.feasible_s is None:
        print(f"no swing-up found within the horizons tried (|{plant.input_names[0]}| <= {force:g}, "
              f"|{plant.q_names[0]}| <= {args.travel:g})")
        return 1
    lo = "-" if r.infeasible_s is None else f"{r.infeasible_s:.4g}"
    print(f"{plant.name} swing-up minimum time with |{plant.input_names[0]}| <= {force:g} {plant.input_units[0]}, "
          f"|{plant.q_names[0]}| <= {args.travel:g}: infeasible at {lo} s, feasible at {r.feasible_s:.4g} s")
    print(f"witness (re-simulated): peak |{plant.input_names[0]}| {r.peak_force_n:.3f}, "
          f"peak |{plant.q_names[0]}| {r.peak_travel_m:.3f}")
    origin = "read from the cache" if r.from_cache else "computed"
    print(f"{r.solves} solver runs; {origin} in {took:.1f} s (the computation took {r.seconds:.1f} s)")
    if args.plot:
        plot(r, args.plot)
        print(f"wrote {args.plot}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
