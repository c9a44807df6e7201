"""The physical limit: from which initial states can ANY admissible input history bring
the plant to its equilibrium?

This is the yardstick the controllers' regions are measured against. For an initial
state ``x0`` a nonlinear program asks for an input history within the input limit
that keeps the state within its limits (the rig's rail, the pendulum within a window)
and reaches the equilibrium at the horizon ``T``; the program is a direct collocation
(Legendre-Gauss-Radau points, degree 3, piecewise-constant input per interval) built
with casadi and solved by IPOPT. It minimises the largest scaled terminal error ``s``
(so that every initial state gives a well-posed problem), and ``x0`` counts as
feasible when ``s`` is below ``TERMINAL_TOL`` *and* the re-simulation confirms it:
the input found is replayed on the plant's own compiled right-hand side (RK4, fine
steps), with a tracking feedback around the planned trajectory (an open-loop replay
of an unstable plant amplifies the collocation error by e^(3.6 T)), then held at
the equilibrium by the LQR; the re-simulated run must stay inside every limit and
end within the tolerance. The program's limits are ``MARGIN`` tighter than the
physical ones so that the tracking feedback has room to act.

So the set found is an inner estimate of the true one: a point counts only with a
re-simulated trajectory that witnesses it. Where a controller recovers from a point
the program missed (a local optimum of IPOPT), its own run is a witness too, and the
report counts the point in the limit and says so.
"""

from __future__ import annotations

import hashlib
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from plants.base import Plant

from ..jsonout import strict_dumps

TERMINAL_TOL = 1e-6      # scaled terminal error of the program counted as "reached"
MARGIN = 0.998            # the program's input and state limits, as a fraction of the physical ones
FORMULATION = "radau3-minmax-terminal-v1"  # part of the cache key


@dataclass(frozen=True)
class LimitProblem:
    """Reach ``x = 0`` at ``horizon_s`` from ``x0`` with |u_j| <= u_max_j, |x_i| <= x_max_i.

    ``dynamics(x, u)`` builds the casadi expression of dx/dt; ``u_eq`` is the input at
    the equilibrium (the program's input is u_eq + v with |u_eq + v| <= u_max);
    ``x_scale`` scales the terminal error (metres and radians against their velocities).
    ``resimulate(x0, u_seq, x_plan)`` replays a plan on an independent simulation and
    returns (ok, final scaled error, description)."""

    name: str
    nx: int
    nu: int
    dynamics: Callable
    u_max: np.ndarray
    x_max: np.ndarray
    x_scale: np.ndarray
    horizon_s: float
    intervals: int
    u_eq: np.ndarray = field(default_factory=lambda: np.zeros(0))
    resimulate: Callable | None = None
    key: str = ""

    def describe(self) -> str:
        lim = ", ".join(f"|u{j}| <= {v:g}" for j, v in enumerate(self.u_max) if np.isfinite(v)) or "no input limit"
        st = ", ".join(f"|x{i}| <= {v:.4g}" for i, v in enumerate(self.x_max) if np.isfinite(v)) or "no state limit"
        return (f"direct collocation (Radau, degree 3), {self.intervals} intervals over {self.horizon_s:g} s, "
                f"{lim}, {st} (program {100 * (1 - MARGIN):g}% inside them), IPOPT; every point re-simulated")


@dataclass
class LimitPoint:
    feasible: bool            # re-simulated witness found
    program_error: float      # the program's scaled terminal error (inf: solver failure)
    resimulated: bool         # the re-simulation confirmed it (False also when not tried)
    note: str = ""
    u: np.ndarray | None = None      # the plan: intervals x nu (piecewise constant)
    x: np.ndarray | None = None      # states at the interval starts: (intervals + 1) x nx


class LimitSolver:
    """One compiled NLP per problem, re-solved for each initial state (warm-started)."""

    def __init__(self, problem: LimitProblem, *, max_iter: int = 400) -> None:
        import casadi as ca

        self.problem = pr = problem
        nx, nu, N = pr.nx, pr.nu, pr.intervals
        h = pr.horizon_s / N
        d = 3
        tau = np.append(0.0, ca.collocation_points(d, "radau"))
        C = np.zeros((d + 1, d + 1))
        D = np.zeros(d + 1)
        for j in range(d + 1):
            coeff = np.poly1d([1.0])
            for r in range(d + 1):
                if r != j:
                    coeff *= np.poly1d([1.0, -tau[r]]) / (tau[j] - tau[r])
            D[j] = coeff(1.0)
            dcoeff = np.polyder(coeff)
            for r in range(d + 1):
                C[j, r] = dcoeff(tau[r])
        xs, us = ca.SX.sym("x", nx), ca.SX.sym("u", nu)
        f = ca.Function("f", [xs, us], [pr.dynamics(xs, us)])
        x0 = ca.MX.sym("x0", nx)
        u_eq = np.zeros(nu) if pr.u_eq.size == 0 else pr.u_eq
        w, lbw, ubw, g, lbg, ubg = [], [], [], [], [], []
        xmax = np.where(np.isfinite(pr.x_max), MARGIN * pr.x_max, 1e20)
        umax = np.where(np.isfinite(pr.u_max), MARGIN * pr.u_max, 1e20)
        self._layout = []  # (kind, k) per variable block, to read the solution back
        Xk = ca.MX.sym("X0", nx)
        w.append(Xk); lbw += list(-xmax); ubw += list(xmax); self._layout.append(("x", 0))
        g.append(Xk - x0); lbg += [0.0] * nx; ubg += [0.0] * nx
        for k in range(N):
            Uk = ca.MX.sym(f"U{k}", nu)
            w.append(Uk); lbw += list(-umax); ubw += list(umax); self._layout.append(("u", k))
            Xc = []
            for j in range(d):
                Xkj = ca.MX.sym(f"X{k}_{j}", nx)
                w.append(Xkj); lbw += list(-xmax); ubw += list(xmax); self._layout.append(("c", k))
                Xc.append(Xkj)
            Xend = D[0] * Xk
            for j in range(1, d + 1):
                xp = C[0, j] * Xk
                for r in range(d):
                    xp = xp + C[r + 1, j] * Xc[r]
                g.append(h * f(Xc[j - 1], Uk + u_eq) - xp); lbg += [0.0] * nx; ubg += [0.0] * nx
                Xend = Xend + D[j] * Xc[j - 1]
            Xk = ca.MX.sym(f"X{k + 1}", nx)
            w.append(Xk); lbw += list(-xmax); ubw += list(xmax); self._layout.append(("x", k + 1))
            g.append(Xend - Xk); lbg += [0.0] * nx; ubg += [0.0] * nx
        s = ca.MX.sym("s")
        w.append(s); lbw.append(0.0); ubw.append(1e3); self._layout.append(("s", 0))
        scaled = Xk / pr.x_scale
        g.append(scaled - s); lbg += [-1e20] * nx; ubg += [0.0] * nx
        g.append(scaled + s); lbg += [0.0] * nx; ubg += [1e20] * nx
        uscale = np.where(np.isfinite(pr.u_max), pr.u_max, 1.0)
        reg = sum(ca.sumsqr(wi / uscale) for wi, (kind, _) in zip(w, self._layout) if kind == "u")
        J = s + 1e-7 * reg / N
        W = ca.vertcat(*w)
        self._sizes = [int(wi.numel()) for wi in w]
        opts = {"ipopt.print_level": 0, "print_time": False, "ipopt.sb": "yes", "ipopt.max_iter": max_iter,
                "ipopt.tol": 1e-9, "ipopt.acceptable_tol": 1e-7, "ipopt.mu_strategy": "adaptive", "expand": True}
        self._solver = ca.nlpsol("limit", "ipopt", {"x": W, "f": J, "g": ca.vertcat(*g), "p": x0}, opts)
        self._lbw, self._ubw = np.array(lbw), np.array(ubw)
        self._lbg, self._ubg = np.array(lbg), np.array(ubg)
        self._u_eq = u_eq
        self._warm: np.ndarray | None = None
        self.last_note = ""
        self._warm_lam: tuple[np.ndarray, np.ndarray] | None = None

    def _initial_guess(self, x0: np.ndarray) -> np.ndarray:
        """States sliding linearly from x0 to 0, zero input, slack at the start's size."""
        pr, N = self.problem, self.problem.intervals
        parts = []
        for (kind, k), size in zip(self._layout, self._sizes):
            if kind in ("x", "c"):
                parts.append(x0 * (1.0 - k / N))
            elif kind == "u":
                parts.append(np.zeros(size))
            else:
                parts.append([float(np.max(np.abs(x0 / pr.x_scale)))])
        return np.concatenate([np.ravel(p) for p in parts])

    def solve(self, x0: np.ndarray, warm: np.ndarray | None = None) -> tuple[float, np.ndarray, np.ndarray, np.ndarray]:
        """(scaled terminal error, inputs N x nu, interval-start states (N+1) x nx, raw solution)."""
        pr = self.problem
        x0 = np.asarray(x0, dtype=float)
        if np.any(np.abs(x0) > np.where(np.isfinite(pr.x_max), MARGIN * pr.x_max, np.inf)):
            return math.inf, np.zeros((pr.intervals, pr.nu)), np.zeros((pr.intervals + 1, pr.nx)), np.zeros(0)
        guess = warm if warm is not None else self._initial_guess(x0)
        sol = self._solver(x0=guess, p=x0, lbx=self._lbw, ubx=self._ubw, lbg=self._lbg, ubg=self._ubg)
        stats = self._solver.stats()
        wopt = np.array(sol["x"]).ravel()
        us, xs, at, s = [], [], 0, math.inf
        for (kind, k), size in zip(self._layout, self._sizes):
            block = wopt[at:at + size]
            at += size
            if kind == "u":
                us.append(block + self._u_eq)
            elif kind == "x":
                xs.append(block)
            elif kind == "s":
                s = float(block[0])
        ok = stats.get("success", False) or stats.get("return_status") in ("Solve_Succeeded", "Solved_To_Acceptable_Level")
        g = np.array(sol["g"]).ravel()
        viol = float(np.max(np.maximum(self._lbg - g, 0.0) + np.maximum(g - self._ubg, 0.0)))
        if not ok and viol > 1e-6:
            s = math.inf
        return s, np.array(us), np.array(xs), wopt

    def point(self, x0: np.ndarray, warm: np.ndarray | None = None) -> tuple[LimitPoint, np.ndarray]:
        s, u, x, wopt = self.solve(x0, warm)
        if not s < TERMINAL_TOL:
            return LimitPoint(False, s, False, "no input history found"), wopt
        if self.problem.resimulate is None:
            return LimitPoint(True, s, False, "not re-simulated", u, x), wopt
        ok, err, note = self.problem.resimulate(np.asarray(x0, dtype=float), u, x)
        self.last_note = note
        return LimitPoint(bool(ok), s, bool(ok), note, u, x), wopt


def problem(name: str, dynamics: Callable, *, u_max, x_max, x_scale, horizon_s: float, intervals: int,
            tol, substeps: int = 20) -> LimitProblem:
    """A limit problem for any ``dynamics(x, u)`` (casadi), re-simulated open loop: the plan's
    inputs replayed by RK4 at ``substeps`` steps per interval on the same dynamics evaluated
    numerically (for plants that are not open-loop unstable; plants use :func:`plant_problem`)."""
    import casadi as ca

    u_max = np.asarray(u_max, dtype=float)
    x_max = np.asarray(x_max, dtype=float)
    nx, nu = len(x_max), len(u_max)
    xs, us = ca.SX.sym("x", nx), ca.SX.sym("u", nu)
    f = ca.Function("f", [xs, us], [dynamics(xs, us)])
    tolv = np.broadcast_to(np.asarray(tol, dtype=float), (nx,))

    def resimulate(x0: np.ndarray, u: np.ndarray, xplan: np.ndarray) -> tuple[bool, float, str]:
        h = horizon_s / len(u) / substeps
        x = x0.copy()
        for k in range(len(u)):
            uk = np.clip(u[k], -u_max, u_max)
            for _ in range(substeps):
                k1 = np.array(f(x, uk)).ravel()
                k2 = np.array(f(x + 0.5 * h * k1, uk)).ravel()
                k3 = np.array(f(x + 0.5 * h * k2, uk)).ravel()
                k4 = np.array(f(x + h * k3, uk)).ravel()
                x = x + h / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
                if np.any(np.abs(x) > x_max):
                    return False, math.inf, "the replay leaves the limits"
        err = float(np.max(np.abs(x) / tolv))
        return err <= 1.0, err, "re-simulated" if err <= 1.0 else f"the replay ends {err:.2g} x the tolerance away"

    key = hashlib.sha256(repr((name, [float(v) for v in u_max], [float(v) for v in x_max], horizon_s, intervals,
                               FORMULATION, MARGIN)).encode()).hexdigest()[:20]
    return LimitProblem(name=name, nx=nx, nu=nu, dynamics=dynamics, u_max=u_max, x_max=x_max,
                        x_scale=np.asarray(x_scale, dtype=float), horizon_s=horizon_s, intervals=intervals,
                        resimulate=resimulate, key=key)


# -- problems from plants -----------------------------------------------------------------
def _casadi_dynamics(plant: Plant, params: list[float] | None = None) -> Callable:
    """dx/dt of the plant's physical model as a casadi expression builder."""
    import casadi as ca
    import sympy as sp

    model = plant.physical_model()
    values = plant.param_vector() if params is None else params
    subs = {model.params[k]: sp.Float(v, 17) for k, v in zip(plant.params, values)}
    M = model.mass_matrix.xreplace(subs)
    F = model.forces.xreplace(subs)
    syms = list(model.q) + list(model.p) + list(model.tau)
    mods = [{"sin": ca.sin, "cos": ca.cos, "tan": ca.tan, "exp": ca.exp, "sqrt": ca.sqrt, "Abs": ca.fabs,
             "atan": ca.atan, "atan2": ca.atan2, "tanh": ca.tanh, "log": ca.log, "sign": ca.sign}, "math"]
    n = plant.n
    fM = [[sp.lambdify(syms, M[i, j], modules=mods) for j in range(n)] for i in range(n)]
    fF = [sp.lambdify(syms, F[i], modules=mods) for i in range(n)]

    def dynamics(x, u):
        args = [x[i] for i in range(2 * n)] + [u[j] for j in range(u.numel())]
        Mx = ca.vertcat(*[ca.horzcat(*[fM[i][j](*args) for j in range(n)]) for i in range(n)])
        Fx = ca.vertcat(*[fF[i](*args) for i in range(n)])
        acc = ca.solve(Mx, Fx)
        return ca.vertcat(*[x[n + i] for i in range(n)], acc)

    return dynamics


def angle_window(plant: Plant) -> float:
    """How far the unactuated angles may swing in the program: +-pi/2 (recovery, not
    swing-up), unless the book's own initial condition lies beyond it."""
    ic = plant.initial_state()
    worst = max([abs(ic[i]) for i in plant.unactuated_index
                 if plant.state_units.get(plant.q_names[i], "rad") == "rad"] or [0.0])
    return math.pi / 2 if worst < math.pi / 2 else math.inf


def plant_state_bound(plant: Plant) -> np.ndarray:
    """The limits of the program: the plant's state limits, the angle window on the
    unactuated angles, nothing else."""
    bound = np.full(2 * plant.n, np.inf)
    window = angle_window(plant)
    for i, name in enumerate(plant.q_names):
        if name in plant.state_limits:
            bound[i] = plant.state_limits[name]
        elif i in plant.unactuated_index and plant.state_units.get(name, "rad") == "rad":
            bound[i] = window
    return bound


def plant_problem(plant: Plant, *, input_limit: tuple[float, ...] | None, state_bound: np.ndarray | None = None,
                  horizon_s: float = 5.0, intervals: int = 100, tol: np.ndarray | None = None,
                  rate_hz: float = 1000.0) -> LimitProblem:
    """The limit problem of a plant: its physical input limit (None: unlimited) and state
    limits, re-simulated on the plant's compiled RHS with tracking around the plan and
    the LQR at the end."""
    from plants.numeric import compiled_plant

    from ..controller.linear import linearise
    from ..controller.lqr import design_lqr
    from ..sim.region import default_tolerance

    lin = linearise(plant)
    m = len(plant.input_names)
    u_max = np.full(m, np.inf) if input_limit is None else np.asarray(input_limit, dtype=float)
    x_max = plant_state_bound(plant) if state_bound is None else np.asarray(state_bound, dtype=float)
    x_scale = np.concatenate([np.full(plant.n, 1.0), np.full(plant.n, 3.0)])
    tolv = default_tolerance(plant) if tol is None else np.asarray(tol, dtype=float)
    cp = compiled_plant(plant)
    P = cp.params()
    lqr = design_lqr(plant, input_limit=input_limit, dt=1.0 / rate_hz)
    K = np.asarray(lqr.K)
    tau_eq = lin.tau_eq

    def intervals_hold(u: np.ndarray, xplan: np.ndarray) -> bool:
        """Each interval of the plan replayed from the plan's own state at its start: the plan
        is a trajectory of the compiled plant to within the tolerance (scaled per interval)."""
        N = len(u)
        h_int = horizon_s / N
        sub = max(10, int(round(h_int * rate_hz * 5)))
        work = cp.work()
        for k in range(N):
            x = xplan[k].copy()
            tau = np.clip(u[k], -u_max, u_max)
            for _ in range(sub):
                cp.rk4_step(x, tau, P, h_int / sub, work)
            if not np.all(np.abs(x - xplan[k + 1]) <= 1e-3 * (1.0 + np.abs(xplan[k + 1]))):
                return False
        return True

    def resimulate(x0: np.ndarray, u: np.ndarray, xplan: np.ndarray) -> tuple[bool, float, str]:
        ok, err, note = replay(x0, u, xplan)
        if ok or not np.all(np.isinf(u_max)):
            return ok, err, note
        # Unlimited inputs make violent plans (an arm at 60 rad/s) that a fixed tracking gain
        # cannot follow over the horizon: there the plan is checked interval by interval.
        if intervals_hold(u, xplan):
            return True, err, ("re-simulated interval by interval (with no input limit the whole-horizon "
                               "replay with a fixed tracking gain does not hold the plan: " + note + ")")
        return ok, err, note

    def replay(x0: np.ndarray, u: np.ndarray, xplan: np.ndarray) -> tuple[bool, float, str]:
        N = len(u)
        h_int = horizon_s / N
        steps = max(1, int(round(h_int * rate_hz)))
        sub = 5
        hh = h_int / steps / sub
        x = x0.copy()
        work = cp.work()
        tau = np.zeros(m)
        hold = int(3.0 * rate_hz)
        for k in range(N):
            for s in range(steps):
                frac = s / steps
                ref = (1 - frac) * xplan[k] + frac * xplan[k + 1]
                tau[:] = np.clip(u[k] - K @ (x - ref), -u_max, u_max)
                for _ in range(sub):
                    cp.rk4_step(x, tau, P, hh, work)
                if np.any(np.abs(x) > x_max) or not np.all(np.isfinite(x)):
                    return False, math.inf, f"the replay leaves the limits at t = {(k + frac) * h_int:.2f} s"
        for s in range(hold):
            tau[:] = np.clip(tau_eq - K @ x, -u_max, u_max)
            for _ in range(sub):
                cp.rk4_step(x, tau, P, 1.0 / rate_hz / sub, work)
            if np.any(np.abs(x) > x_max) or not np.all(np.isfinite(x)):
                return False, math.inf, "the replay leaves the limits while the LQR holds the end"
        err = float(np.max(np.abs(x) / tolv))
        return err <= 1.0, err, "re-simulated" if err <= 1.0 else f"the replay ends {err:.2g} x the tolerance away"

    key = _problem_key(plant, u_max, x_max, horizon_s, intervals)
    return LimitProblem(name=plant.name, nx=2 * plant.n, nu=m, dynamics=_casadi_dynamics(plant), u_max=u_max,
                        x_max=x_max, x_scale=x_scale, horizon_s=horizon_s, intervals=intervals, u_eq=tau_eq,
                        resimulate=resimulate, key=key)


def _problem_key(plant: Plant, u_max, x_max, horizon_s, intervals) -> str:
    from plants.numeric import plant_module_key

    text = repr((plant.name, plant_module_key(plant), tuple(plant.param_vector()), [float(v) for v in u_max],
                 [float(v) for v in x_max], float(horizon_s), int(intervals), FORMULATION, MARGIN, TERMINAL_TOL))
    return hashlib.sha256(text.encode()).hexdigest()[:20]


# -- along a direction and on a grid ------------------------------------------------------
@dataclass
class LimitAlong:
    scale: float              # largest feasible multiple of the direction found
    infeasible_above: float   # the smallest multiple found infeasible (bisection bracket)
    solves: int
    note: str = ""


def limit_along(solver: LimitSolver, direction: np.ndarray, *, lo: float = 0.0, hi: float = 1.0,
                iters: int = 10, progress: Callable[[int, int], None] | None = None) -> LimitAlong:
    """Largest s in [lo, hi] with s * direction feasible, by bisection (warm-started).

    ``hi`` is doubled until infeasible (at most 6 times) when it is feasible itself."""
    d = np.asarray(direction, dtype=float)
    solves = 0
    warm = None
    pt, w = solver.point(hi * d)
    solves += 1
    grow = 0
    while pt.feasible and grow < 6:
        lo, hi = hi, 2.0 * hi
        pt, w = solver.point(hi * d, w)
        solves += 1
        grow += 1
    if pt.feasible:
        return LimitAlong(hi, math.inf, solves, "feasible as far as it looked")
    for i in range(iters):
        mid = 0.5 * (lo + hi)
        pt, w2 = solver.point(mid * d, warm)
        solves += 1
        if pt.feasible:
            lo, warm = mid, w2
        else:
            hi = mid
        if progress:
            progress(i + 1, iters)
    return LimitAlong(lo, hi, solves)


@dataclass
class LimitGrid:
    q_values: np.ndarray
    p_values: np.ndarray
    feasible: np.ndarray        # bool, len(q) x len(p)
    program_only: int           # points the program reached but the replay did not confirm
    solves: int
    description: str

    @property
    def share(self) -> float:
        return float(self.feasible.mean())

    def as_dict(self) -> dict:
        return {"q_values": self.q_values.tolist(), "p_values": self.p_values.tolist(),
                "feasible": self.feasible.astype(int).tolist(), "program_only": self.program_only,
                "solves": self.solves, "description": self.description}

    @staticmethod
    def from_dict(d: dict) -> "LimitGrid":
        return LimitGrid(np.array(d["q_values"]), np.array(d["p_values"]), np.array(d["feasible"], dtype=bool),
                         int(d["program_only"]), int(d["solves"]), d["description"])


def limit_grid(solver: LimitSolver, n: int, index: int, q_values: np.ndarray, p_values: np.ndarray, *,
               symmetric: bool = True, progress: Callable[[int, int], None] | None = None) -> LimitGrid:
    """Feasibility on the grid of initial (q_index, q_index_dot), other states 0.

    Each row (one q_dot) is taken to be feasible on one interval of q (true of the cart
    plants' grids, checked on the full cart-pole grid: ``tests/test_limit.py``): the walk
    finds a feasible cell near where the previous row's interval was centred, then each
    end of the interval starting from the previous row's end, stepping one cell at a time.
    With ``symmetric`` (the plant is odd, x -> -x maps solutions to solutions, as for the
    cart plants) only half of the rows are solved and mirrored."""
    nq, npv = len(q_values), len(p_values)
    feas = np.zeros((nq, npv), dtype=bool)
    state = {"program_only": 0, "solves": 0}
    mirror_ok = symmetric and np.allclose(q_values, -q_values[::-1]) and np.allclose(p_values, -p_values[::-1])
    mid = npv // 2
    rows = list(range(mid, npv)) if mirror_ok else list(range(mid, npv)) + list(range(mid - 1, -1, -1))
    cache: dict[tuple[int, int], bool] = {}

    def feasible(i: int, j: int) -> bool:
        if (i, j) not in cache:
            x0 = np.zeros(2 * n)
            x0[index] = q_values[i]
            x0[n + index] = p_values[j]
            pt, _ = solver.point(x0)
            state["solves"] += 1
            if not pt.feasible and pt.program_error < TERMINAL_TOL:
                state["program_only"] += 1
            cache[(i, j)] = pt.feasible
        return cache[(i, j)]

    def row_interval(j: int, guess: tuple[int, int] | None) -> tuple[int, int] | None:
        centre = nq // 2 if guess is None else (guess[0] + guess[1]) // 2
        seed = None
        for off in range(nq):
            for i in (centre - off, centre + off):
                if 0 <= i < nq and feasible(i, j):
                    seed = i
                    break
            if seed is not None:
                break
        if seed is None:
            return None
        lo_guess, hi_guess = (seed, seed) if guess is None else (min(max(guess[0], 0), seed), max(min(guess[1], nq - 1), seed))
        lo = lo_guess
        if feasible(lo, j):
            while lo - 1 >= 0 and feasible(lo - 1, j):
                lo -= 1
        else:
            while not feasible(lo + 1, j):
                lo += 1
            lo += 1
        hi = hi_guess
        if feasible(hi, j):
            while hi + 1 < nq and feasible(hi + 1, j):
                hi += 1
        else:
            while not feasible(hi - 1, j):
                hi -= 1
            hi -= 1
        return lo, hi

    guess = None
    for count, j in enumerate(rows):
        if j == mid - 1:
            guess = None if not feas[:, mid].any() else (int(np.argmax(feas[:, mid])), int(nq - 1 - np.argmax(feas[::-1, mid])))
        interval = row_interval(j, guess)
        if interval is not None:
            feas[interval[0]:interval[1] + 1, j] = True
            guess = interval
        if mirror_ok:
            feas[:, npv - 1 - j] = feas[::-1, j]
        if progress:
            progress(count + 1, len(rows))
    return LimitGrid(q_values, p_values, feas, state["program_only"], state["solves"], solver.problem.describe())


def _cache_path(problem_key: str, what) -> Path:
    from plants.codegen import cache_dir

    key = hashlib.sha256(repr((problem_key, what)).encode()).hexdigest()[:20]
    return Path(cache_dir()) / f"rtctl_limit_{key}.json"


def _store(path: Path, data: dict) -> None:
    tmp = path.with_suffix(f".{id(data)}.tmp")
    tmp.write_text(strict_dumps(data))
    tmp.replace(path)


def _kept(problem_key: str, what, compute: Callable[[], dict]) -> dict:
    """``compute()``'s JSON-able answer, kept on disk under the problem and ``what`` (a file
    that cannot be read back is computed again)."""
    path = _cache_path(problem_key, what)
    if path.is_file():
        try:
            return json.loads(path.read_text())
        except ValueError:
            pass
    data = compute()
    _store(path, data)
    return data


def cached(problem_key: str, what, compute: Callable[[], LimitAlong]) -> dict:
    """A limit along a direction, kept on disk (it depends only on the problem and ``what``)."""
    def answer() -> dict:
        r = compute()
        return {"scale": r.scale, "infeasible_above": r.infeasible_above if math.isfinite(r.infeasible_above) else None,
                "solves": r.solves, "note": r.note}
    return _kept(problem_key, what, answer)


def cached_point(problem_key: str, what, compute: Callable[[], LimitPoint]) -> dict:
    """One point's verdict, kept on disk."""
    def answer() -> dict:
        pt = compute()
        return {"feasible": bool(pt.feasible), "resimulated": bool(pt.resimulated),
                "program_error": None if not math.isfinite(pt.program_error) else float(pt.program_error),
                "note": pt.note}
    return _kept(problem_key, what, answer)


def cached_limit_grid(problem: LimitProblem, n: int, index: int, q_values: np.ndarray, p_values: np.ndarray,
                      progress: Callable[[int, int], None] | None = None,
                      solver: Callable[[], LimitSolver] | None = None) -> LimitGrid:
    """:func:`limit_grid`, kept on disk: it depends only on the plant, its limits and the grid."""
    path = _cache_path(problem.key, ("grid", index, np.round(q_values, 9).tolist(), np.round(p_values, 9).tolist()))
    if path.is_file():
        try:
            return LimitGrid.from_dict(json.loads(path.read_text()))
        except (ValueError, KeyError):
            pass
    grid = limit_grid(solver() if solver else LimitSolver(problem), n, index, q_values, p_values, progress=progress)
    _store(path, grid.as_dict())
    return grid
