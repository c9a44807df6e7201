"""What ``rtctl tune`` scores: the objective, the constraints and the evaluator that runs a
family's candidates on them, in compiled batches (:func:`rtctl.sim.rollout.batch_runs`).

Objectives (what is scored, the same for both families):

- ``region``: the share of a 2-D grid of initial (q1, q1_dot) recovered (the cart-pole's
  theta0 x theta_dot0), within the state limits;
- ``book``: the largest recovered multiple of the book's initial condition (bisection);
- ``swing``: from the book's condition, how soon the first unactuated coordinate stays
  within ``swing_tol`` (the crane's swing below 0.01 rad).

Constraints (penalties, each scaled by its threshold): settling from the probe (the
book's condition), RMS input at rest (the run from 3 counts off the equilibrium, second
half), the slowest closed-loop pole, the actuated coordinate's offset at the end of the
probe, the peak input from the probe. A small tie-break prefers faster, quieter designs
among those with the same score, and the law's search designs no worse than its LQR peer
on those figures (:func:`peer_excess`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from plants.base import Plant

from ..controller.kernel import Kernel
from ..sim.region import (FLOOR_COUNTS, FLOOR_MARGIN, Scenario, floor_within_caps, kalman_for)
from ..sim.rollout import (COL_FINAL, COL_OUTCOME, COL_PEAK, COL_RMS_REST, COL_SETTLE, COL_SWING, OUTCOME_CONVERGED,
                       LoopSpec, batch_runs)
from .families import Family


@dataclass(frozen=True)
class Constraints:
    """Limits a design must respect; None: not constrained."""

    settle_s: float | None = None        # settling from the probe
    rms_input: float | None = None       # RMS input at rest (digital: the quantisation floor's)
    slowest_pole: float | None = None    # the largest real part of the linearised closed loop
    final_offset: float | None = None    # |actuated coordinate| at the end of the probe
    peak_input: float | None = None      # largest |input| from the probe

    def as_dict(self) -> dict:
        return {k: v for k, v in self.__dict__.items() if v is not None}


@dataclass(frozen=True)
class Objective:
    kind: str                              # "region" | "book" | "swing"
    scenario: Scenario
    probe: np.ndarray                      # the settling probe's initial state (the book's)
    constraints: Constraints = field(default_factory=Constraints)
    index: int = 0                         # region: the coordinate of the grid
    q_values: np.ndarray | None = None
    p_values: np.ndarray | None = None
    symmetric: bool = False                # region: x -> -x symmetric plant (half the grid is run)
    direction: np.ndarray | None = None    # book: the direction scaled
    scale_hi: float = 4.0
    swing_index: int = -1                  # swing: the coordinate timed, within swing_tol
    swing_tol: float = 0.01
    internal_hz: float = 2000.0            # the search's plant integration (the certificate uses the scenario's)

    def walk_scales(self) -> np.ndarray:
        """The multiples of ``direction`` the book objective walks (all run in parallel)."""
        if self.scale_hi <= 1.5:
            return np.round(np.concatenate([[0.02, 0.05], np.arange(0.1, self.scale_hi + 1e-9, 0.025)]), 4)
        # the certificate's own walk steps 0.05 (BOOK_SCALES): 0.05 up to 1.2 (the book's condition
        # itself is on it), then coarser
        fine = np.arange(0.1, 1.2 + 1e-9, 0.05)
        coarse = np.arange(1.3, self.scale_hi + 1e-9, 0.1 if self.scale_hi <= 2.0 else 0.25)
        return np.round(np.concatenate([[0.02, 0.05], fine, coarse]), 4)

    def describe(self) -> str:
        if self.kind == "region":
            return (f"share of the {len(self.q_values)} x {len(self.p_values)} grid of initial (q, q_dot) "
                    f"[{self.q_values[0]:g}, {self.q_values[-1]:g}] x [{self.p_values[0]:g}, {self.p_values[-1]:g}] "
                    f"recovered in the {self.scenario.name} scenario")
        if self.kind == "book":
            return f"largest recovered multiple of the book's initial condition ({self.scenario.name})"
        return (f"time until the swing stays within {self.swing_tol:g} from the book's initial condition "
                f"({self.scenario.name})")


@dataclass
class Evaluation:
    """The figures of one candidate."""

    score: float                   # region share, book scale, or -swing time (larger is better)
    value: float                   # what the optimiser minimises
    settle_s: float | None
    rms_input: float
    slowest_pole: float
    final_offset: float
    peak_input: float
    swing_s: float | None
    violations: dict

    def as_dict(self) -> dict:
        return {"score": self.score, "settle_s": self.settle_s, "rms_input_at_rest": self.rms_input,
                "slowest_pole": self.slowest_pole, "final_offset": self.final_offset, "peak_input": self.peak_input,
                "swing_s": self.swing_s, "violations": self.violations}


def book_direction(plant: Plant) -> np.ndarray:
    """The book's initial condition: every objective's settling probe, the direction the
    book objective scales."""
    d = np.array(plant.initial_state(), dtype=float)
    if not np.any(d):
        raise ValueError(f"{plant.name} has no initial condition to scale")
    return d


@dataclass(frozen=True)
class TuneConfig:
    """What a search is given: the objective and the input limit its candidates are scored
    under (the evaluator's), the seed and the budget (the search's)."""

    objective: Objective
    input_limit: tuple[float, ...] | None
    seed: int = 0
    budget: int = 240             # candidates evaluated by the search (the start included)
    # plant parameter vectors besides the model's that every candidate is also scored on
    # (``tune --robust``): its score is the worst of them; the constraints stay the model's
    plant_params: tuple[tuple[float, ...], ...] = ()
    dask: str | None = None       # a Dask scheduler's address: the populations run on its workers


class Evaluator:
    """Scores candidates of a family on an objective, in compiled batches."""

    def __init__(self, kernel: Kernel, family: Family, config: TuneConfig, reference: Evaluation | None = None) -> None:
        self.kernel, self.family, self.config = kernel, family, config
        self.reference = reference  # the peer's best: ties are broken towards designs no worse than it
        self.plant = kernel.plant
        obj = config.objective
        sc = obj.scenario
        self.spec = LoopSpec(duration_s=sc.duration_s, rate_hz=sc.rate_hz, internal_hz=obj.internal_hz,
                             delay_steps=sc.delay_steps, state_bound=sc.state_bound, tol=sc.tol,
                             estimator=sc.estimator, estimator_start=sc.estimator_start,
                             swing_index=obj.swing_index, swing_tol=obj.swing_tol)
        n = self.plant.n
        self.nx = 2 * n
        self.floor_x0 = None
        if sc.estimator is not None:
            self.floor_x0 = np.zeros(self.nx)
            self.floor_x0[:n] = FLOOR_COUNTS * sc.estimator.resolution
        self.grid = None
        if obj.kind == "region":
            qq, pp = np.meshgrid(obj.q_values, obj.p_values, indexing="ij")
            grid = np.zeros((qq.size, self.nx))
            grid[:, obj.index] = qq.ravel()
            grid[:, n + obj.index] = pp.ravel()
            self.weights = np.ones(len(grid))
            if obj.symmetric:  # x -> -x: run one of each mirrored pair, count it twice
                keep = []
                seen = set()
                for i, row in enumerate(grid):
                    key = tuple(np.round(row, 12))
                    mkey = tuple(np.round(-row, 12))
                    if mkey in seen:
                        continue
                    seen.add(key)
                    keep.append(i)
                self.weights = np.array([1.0 if np.allclose(grid[i], -grid[i]) else 2.0 for i in keep])
                grid = grid[keep]
            self.grid = grid
        self.evaluations = 0
        self.runs = 0

    def _kalman(self, accel: float | None):
        sc = self.config.objective.scenario
        if sc.estimator is None:
            return None
        return kalman_for(self.plant, sc, accel)

    def evaluate(self, thetas: np.ndarray) -> list[Evaluation]:
        """Figures of each row of thetas (one compiled batch per pass)."""
        cands = [self.family.candidate(t) for t in thetas]
        self.evaluations += len(cands)
        live = [i for i, c in enumerate(cands) if c.gains is not None]
        results: list[Evaluation | None] = [None] * len(cands)
        for i, c in enumerate(cands):
            if c.gains is None:
                results[i] = Evaluation(score=0.0, value=10.0, settle_s=None, rms_input=math.inf,
                                        slowest_pole=float(np.max(np.real(c.poles))), final_offset=math.inf,
                                        peak_input=math.inf, swing_s=None, violations={"linearly unstable": True})
        if not live:
            return results  # type: ignore[return-value]
        sc = self.config.objective.scenario
        bufs = np.stack([self.kernel.new_buffer(cands[i].gains, input_limit=self.config.input_limit) for i in live])
        filters = [self._kalman(cands[i].accel_noise) for i in live]
        Ls = None if any(f is None for f in filters) else filters
        tols, rms = self._floors(bufs, Ls, None)
        probe, scores = self._scores(bufs, Ls, tols, None)
        for params in self.config.plant_params:  # --robust: the worst over the plants scored on
            tols_p, _ = self._floors(bufs, Ls, np.asarray(params, dtype=np.float64))
            scores = np.minimum(scores, self._scores(bufs, Ls, tols_p, np.asarray(params, dtype=np.float64))[1])
        ia = self.plant.actuated_index[0]
        for b, i in enumerate(live):
            c = cands[i]
            row = probe[b]
            conv = row[COL_OUTCOME] == OUTCOME_CONVERGED
            settle = float(row[COL_SETTLE] / sc.rate_hz) if conv else None
            swing = float(row[COL_SWING] / sc.rate_hz) if conv else None
            offset = float(abs(row[COL_FINAL + ia]))
            peak = float(row[COL_PEAK])
            pole = float(np.max(np.real(c.poles)))
            results[i] = self._value(float(scores[b]), settle, float(rms[b]), pole, offset, peak, swing)
        return results  # type: ignore[return-value]

    def _floors(self, bufs: np.ndarray, Ls, params: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
        """Each candidate's tolerance and RMS input at rest (digital: from the residual motion
        at rest 3 counts off, which widens the tolerance to its floor), on the plant ``params``."""
        sc = self.config.objective.scenario
        tols = np.tile(sc.tol, (len(bufs), 1))
        rms = np.zeros(len(bufs))
        if self.floor_x0 is not None:
            first = batch_runs(self.kernel, bufs, self.floor_x0[None, :], self.spec, filters=Ls, params=params)[:, 0]
            self.runs += len(bufs)
            for b in range(len(bufs)):
                row = first[b]
                floor = row[COL_FINAL + self.nx:COL_FINAL + 2 * self.nx]
                rms[b] = row[COL_RMS_REST] if row[COL_OUTCOME] in (OUTCOME_CONVERGED, 1) else math.inf
                if math.isfinite(rms[b]) and floor_within_caps(floor):
                    tols[b] = np.maximum(sc.tol, FLOOR_MARGIN * floor)
        return tols, rms

    def _scores(self, bufs: np.ndarray, Ls, tols: np.ndarray, params: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
        """The probe's runs and each candidate's objective score, judged against its own
        floor, on the plant ``params``."""
        obj, sc = self.config.objective, self.config.objective.scenario
        probe = batch_runs(self.kernel, bufs, obj.probe[None, :], self.spec, tols=tols, filters=Ls, params=params)[:, 0]
        self.runs += len(bufs)
        if obj.kind == "region":
            out = batch_runs(self.kernel, bufs, self.grid, self.spec, tols=tols, filters=Ls, params=params)
            self.runs += out.shape[0] * out.shape[1]
            ok = out[:, :, COL_OUTCOME] == OUTCOME_CONVERGED
            return probe, (ok * self.weights).sum(axis=1) / self.weights.sum()
        if obj.kind == "book":
            # the walk of the certificate: the largest scale with every smaller one recovered
            scales = obj.walk_scales()
            out = batch_runs(self.kernel, bufs, np.outer(scales, obj.direction), self.spec, tols=tols,
                             filters=Ls, params=params)
            self.runs += out.shape[0] * out.shape[1]
            ok = out[:, :, COL_OUTCOME] == OUTCOME_CONVERGED
            first_bad = np.where(ok.all(axis=1), len(scales), np.argmin(ok, axis=1))
            return probe, np.where(first_bad > 0, scales[np.maximum(first_bad - 1, 0)], 0.0)
        conv = probe[:, COL_OUTCOME] == OUTCOME_CONVERGED
        swing = probe[:, COL_SWING] / sc.rate_hz
        return probe, np.where(conv, -swing, -sc.duration_s * 2)

    def _value(self, score, settle, rms, pole, offset, peak, swing) -> Evaluation:
        con = self.config.objective.constraints
        dur = self.config.objective.scenario.duration_s
        viol: dict[str, float] = {}
        if con.settle_s is not None:
            s = dur * 1.5 if settle is None else settle
            if s > con.settle_s:
                viol["settle_s"] = (s - con.settle_s) / con.settle_s
        if con.rms_input is not None and not (rms <= con.rms_input):
            viol["rms_input"] = min((rms - con.rms_input) / con.rms_input, 10.0) if math.isfinite(rms) else 10.0
        if con.slowest_pole is not None and pole > con.slowest_pole:
            viol["slowest_pole"] = (pole - con.slowest_pole) / abs(con.slowest_pole)
        if con.final_offset is not None and not (offset <= con.final_offset):
            viol["final_offset"] = min((offset - con.final_offset) / con.final_offset, 10.0) \
                if math.isfinite(offset) else 10.0
        if con.peak_input is not None and peak > con.peak_input:
            viol["peak_input"] = (peak - con.peak_input) / con.peak_input
        kind = self.config.objective.kind
        span = 1.0 if kind == "region" else (self.config.objective.scale_hi if kind == "book" else dur)
        tie = 1e-3 * ((settle if settle is not None else dur) / dur + (min(rms, 10.0) if math.isfinite(rms) else 10.0))
        if self.reference is not None:
            tie += PEER_TIE * min(peer_excess(self.reference, settle if settle is not None else dur * 1.5, rms, pole,
                                              offset), PEER_EXCESS_CAP)
        value = -score / span + sum(min(v, 10.0) for v in viol.values()) + tie
        return Evaluation(score=score, value=value, settle_s=settle, rms_input=rms, slowest_pole=pole,
                          final_offset=offset, peak_input=peak, swing_s=swing, violations=viol)


# Among designs of the same score (the region's coarse grid ties many), the law's search
# prefers one no worse than its LQR peer on the figures the comparison reports beside the
# region: settling, RMS input at rest, the slowest pole, the final offset. The term is a
# tie-break, never a constraint: capped at PEER_TIE * PEER_EXCESS_CAP = 0.003, a quarter of
# one point of a 9 x 9 grid (a constraint on the peer's RMS made the region worse: see
# docs/tuning.md, "Ties and the peer").
PEER_TIE = 1.5e-3
PEER_EXCESS_CAP = 2.0


def peer_excess(peer: Evaluation, settle: float, rms: float, pole: float, offset: float) -> float:
    """How much worse than ``peer`` a design is, summed over settling, RMS input at rest,
    the slowest pole and the final offset, each relative to the peer's figure (0: no worse
    on any). A figure the peer itself lacks (not finite, or 0) is not compared."""
    excess = 0.0
    if peer.settle_s is not None and peer.settle_s > 0:
        excess += max(0.0, settle / peer.settle_s - 1.0)
    for mine, theirs in ((rms, peer.rms_input), (offset, peer.final_offset)):
        if math.isfinite(theirs) and theirs > 0:
            excess += max(0.0, mine / theirs - 1.0) if math.isfinite(mine) else PEER_EXCESS_CAP
    if math.isfinite(peer.slowest_pole) and peer.slowest_pole < 0:
        excess += max(0.0, (pole - peer.slowest_pole) / abs(peer.slowest_pole))
    return excess
