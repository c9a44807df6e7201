"""How a controller holds up when the rig is not its model: the worst case of its figures
over a declared box of the plant's physical parameters.

The controller (its law, its Kalman filter, its tolerances) stays the one designed on the
nominal model; only the simulated plant's parameters move. Each parameter vector of the
box (the nominal, every corner, and seeded uniform samples inside) is run in the digital
scenario for: the share of the 2-D grid recovered, the largest first unactuated coordinate
recovered alone, the settling from the book's condition, the RMS input at rest, and the
linearised closed loop's slowest pole (its own model's law on the true plant's equations).
The default box and its argument are in docs/robustness.md.
"""

from __future__ import annotations

import itertools
import math
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Callable, Mapping

import numpy as np

from plants.base import Plant

from ..controller.kernel import Kernel, load_kernel
from ..sim.region import digital_scenario, judged_scenario, scenario_for, spec_of
from ..sim.rollout import (COL_OUTCOME, COL_RMS_REST, COL_SETTLE, OUTCOME_CONVERGED, OUTCOME_NOT_CONVERGED,
                           batch_runs)
from .certificate import Grid2D, default_grid, largest_along_axis, rest_starts
from .evaluate import book_direction

if TYPE_CHECKING:
    from .evaluate import TuneConfig

# The default box, by the parameter's unit: relative half-widths, or (low, high) factors.
# A lab weighs a cart and a pendulum to a few percent, but the belt, the carriage and the
# cable ride along unweighed; a centre of mass is located, not measured; an inertia is
# computed from a drawing; viscous friction changes with temperature and belt tension.
RELATIVE_BY_UNIT: Mapping[str, float] = {"kg": 0.10, "m": 0.05, "kg m^2": 0.20}
FACTORS_BY_UNIT: Mapping[str, tuple[float, float]] = {"kg/s": (0.5, 2.0), "N s/m": (0.5, 2.0),
                                                      "N m s/rad": (0.5, 2.0)}
FIXED_UNITS = frozenset({"m/s^2"})   # gravity is known
OTHER_RELATIVE = 0.10                # a parameter of any other unit
REST_COUNT = 8                       # rest starts per vector (the certificate runs 32)
REST_S = 30.0                        # for this long each (the RMS over the second half)
MAX_CORNERS = 64                     # beyond, that many corners drawn at random (seeded)


@dataclass(frozen=True)
class ParameterBox:
    """The declared model error: each varied parameter's (low, high) in its own units."""

    ranges: tuple[tuple[str, float, float], ...]

    def __post_init__(self) -> None:
        for name, lo, hi in self.ranges:
            if not (math.isfinite(lo) and math.isfinite(hi)) or lo > hi:
                raise ValueError(f"parameter box: {name} needs finite low <= high, got {lo:g} .. {hi:g}")

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(name for name, _, _ in self.ranges)

    def vectors(self, plant: Plant, samples: int, seed: int = 0,
                max_corners: int = MAX_CORNERS) -> tuple[np.ndarray, list[str]]:
        """The plant's parameter vectors to run, with a label each: the nominal first, then
        every corner of the box (``max_corners`` of them drawn at random, seeded, where there
        are more), then ``samples`` uniform points inside it."""
        names = list(plant.params)
        nominal = np.array(plant.param_vector(), dtype=np.float64)
        index = [names.index(name) for name in self.names]
        rows, labels = [nominal], ["nominal"]
        rng = np.random.default_rng(seed)
        corners = list(itertools.product(*[(lo, hi) for _, lo, hi in self.ranges]))
        if len(corners) > max_corners:
            corners = [corners[i] for i in sorted(rng.choice(len(corners), size=max_corners, replace=False))]
        for corner in corners:
            v = nominal.copy()
            v[index] = corner
            rows.append(v)
            labels.append("corner")
        lo = np.array([lo for _, lo, _ in self.ranges])
        hi = np.array([hi for _, _, hi in self.ranges])
        for _ in range(samples):
            v = nominal.copy()
            v[index] = rng.uniform(lo, hi)
            rows.append(v)
            labels.append("sample")
        return np.array(rows), labels

    def describe(self, plant: Plant) -> str:
        units = plant.param_units or {}
        parts = []
        for name, lo, hi in self.ranges:
            nominal = plant.params[name]
            rel = f" (x{lo / nominal:.3g} to x{hi / nominal:.3g})" if nominal else ""
            unit = units.get(name, "")
            parts.append(f"{name} {lo:.4g} to {hi:.4g}" + (f" {unit}" if unit not in ("", "1") else "") + rel)
        return "; ".join(parts)

    def as_dict(self) -> dict[str, list[float]]:
        return {name: [lo, hi] for name, lo, hi in self.ranges}


def factors_of(plant: Plant, box: ParameterBox, vector: np.ndarray) -> dict[str, float]:
    """Where a parameter vector lies in the box: each varied parameter as a factor of its
    nominal value, or as its value where the nominal is 0 (a friction the model leaves out)."""
    names = list(plant.params)
    return {name: float(vector[names.index(name)] / plant.params[name]) if plant.params[name]
            else float(vector[names.index(name)]) for name in box.names}


def default_parameter_box(plant: Plant) -> ParameterBox:
    """The box a lab would find reasonable (the rule by unit above); parameters that are zero
    in the model (no friction declared) and gravity stay as they are."""
    units = plant.param_units or {}
    ranges = []
    for name, nominal in plant.params.items():
        unit = units.get(name, "")
        if unit in FIXED_UNITS or nominal == 0.0:
            continue
        if unit in FACTORS_BY_UNIT:
            lo, hi = (f * nominal for f in FACTORS_BY_UNIT[unit])
        else:
            rel = RELATIVE_BY_UNIT.get(unit, OTHER_RELATIVE)
            lo, hi = nominal * (1 - rel), nominal * (1 + rel)
        ranges.append((name, min(lo, hi), max(lo, hi)))
    return ParameterBox(tuple(ranges))


def parse_parameter_box(text: str, plant: Plant) -> ParameterBox:
    """``NAME=LO:HI`` as factors of the nominal value, ``NAME=LO..HI`` in the parameter's
    own units, comma-separated; the default box's other parameters are kept."""
    ranges = {name: (lo, hi) for name, lo, hi in default_parameter_box(plant).ranges}
    for item in filter(None, (part.strip() for part in text.split(","))):
        name, sep, value = item.partition("=")
        name = name.strip()
        if not sep or name not in plant.params or (":" not in value and ".." not in value):
            raise ValueError(f"parameter box: {item!r}: expected NAME=LO:HI or NAME=LO..HI with NAME one of "
                             f"{', '.join(plant.params)}")
        absolute = ".." in value
        lo_text, _, hi_text = value.partition(".." if absolute else ":")
        try:
            lo, hi = float(lo_text), float(hi_text)
        except ValueError:
            raise ValueError(f"parameter box: {item!r}: LO and HI must be numbers") from None
        if not absolute:
            lo, hi = lo * plant.params[name], hi * plant.params[name]
        if lo == hi:
            ranges.pop(name, None)  # held at one value: not varied
            continue
        ranges[name] = (lo, hi)
    return ParameterBox(tuple((name, *ranges[name]) for name in plant.params if name in ranges))


def slowest_pole(kernel: Kernel, buf: np.ndarray, params: np.ndarray, eps: float = 1e-6) -> float:
    """The largest real part of the linearised closed loop (the state and the law's integral
    chi) about the equilibrium, the law's model against the plant ``params`` (central
    differences of the compiled closed-loop right-hand side). chi is left out where nothing
    feeds it back (lambda = 0, the LQR peer): its pole at 0 is not the loop's."""
    L = kernel.layout
    nx, n2 = 2 * L.n, L.n2
    work = buf.copy()
    work[L.slice("dt")] = 0.0   # the caller integrates chi: the rhs returns chi' = z1
    work[L.slice("tau_max")] = np.inf
    na = nx + n2
    J = np.zeros((na, na))
    out_p, out_m = np.zeros(na), np.zeros(na)
    P = np.ascontiguousarray(params, dtype=np.float64)
    for j in range(na):
        xa = np.zeros(na)
        xa[j] = eps
        kernel.module._closed_loop_rhs(xa, work, P, out_p)
        xa[j] = -eps
        kernel.module._closed_loop_rhs(xa, work, P, out_m)
        J[:, j] = (out_p - out_m) / (2 * eps)
    if np.allclose(J[:nx, nx:], 0.0, atol=1e-9):
        J = J[:nx, :nx]
    return float(np.max(np.linalg.eigvals(J).real))


@dataclass
class RobustRun:
    """One controller's figures at each parameter vector (None where it never settles)."""

    share: list[float | None]
    fell: list[float | None]   # the grid's share that left the state limits or diverged (not merely slow)
    largest: list[float]
    settle_s: list[float | None]
    rms_at_rest: list[float]
    slowest_pole: list[float]


def vector_figures(plant_name: str, kind: str, gains: Any, params: np.ndarray,
                   grid: Grid2D | None) -> dict[str, float | None]:
    """Every figure of one controller on the plant of ``params``, in the digital scenario,
    judged against the quantisation floor it has on that plant (as the certificate judges
    it on the nominal one). A plain function of picklable arguments: one Dask task."""
    import plants

    plant = plants.get(plant_name)
    kernel = load_kernel(plant, kind=kind)
    buf = kernel.new_buffer(gains, input_limit=plant.input_limit)
    sc = scenario_for(plant, digital_scenario(plant), getattr(gains, "accel_noise", None))
    P = np.ascontiguousarray(params, dtype=np.float64)
    judged, _ = judged_scenario(kernel, buf, sc, params=P)
    out: dict[str, float | None] = {"share": None, "fell": None}
    if grid is not None:
        outcome = batch_runs(kernel, buf, grid.states(plant.n), spec_of(judged), params=P)[0][:, COL_OUTCOME]
        out["share"] = float(np.mean(outcome == OUTCOME_CONVERGED))
        out["fell"] = float(np.mean((outcome != OUTCOME_CONVERGED) & (outcome != OUTCOME_NOT_CONVERGED)))
    out["largest"] = largest_along_axis(kernel, buf, plant, judged, params=P)
    row = batch_runs(kernel, buf, book_direction(plant)[None, :], spec_of(judged), params=P)[0, 0]
    out["settle_s"] = float(row[COL_SETTLE] / judged.rate_hz) if row[COL_OUTCOME] == OUTCOME_CONVERGED else None
    at_rest = batch_runs(kernel, buf, rest_starts(plant, judged, REST_COUNT), spec_of(judged, duration_s=REST_S),
                         params=P)[0]
    out["rms_at_rest"] = float(np.mean(at_rest[:, COL_RMS_REST]))
    out["slowest_pole"] = slowest_pole(kernel, buf, P)
    return out


def run_controller(plant: Plant, kind: str, gains: Any, vectors: np.ndarray, *,
                   grid: Grid2D | None, dask: str | None = None,
                   progress: Callable[[int, int], None] | None = None) -> RobustRun:
    """:func:`vector_figures` at every parameter vector: in this process (the compiled runs
    use every CPU), or one task a vector on the Dask scheduler at ``dask`` (its workers need
    rtctl installed; each compiles the kernel into its own cache the first time)."""
    figures: list[dict[str, float | None]] = []
    if dask is None:
        for i, P in enumerate(vectors):
            figures.append(vector_figures(plant.name, kind, gains, P, grid))
            if progress:
                progress(i + 1, len(vectors))
    else:
        from dask.distributed import Client, as_completed

        with Client(dask) as client:
            futures = [client.submit(vector_figures, plant.name, kind, gains, P, grid, pure=False) for P in vectors]
            for done, _ in enumerate(as_completed(futures), start=1):
                if progress:
                    progress(done, len(vectors))
            figures = client.gather(futures)
    return RobustRun(*([f[name] for f in figures] for name in RobustRun.__dataclass_fields__))


def _worst(values: list[float | None], labels: list[str], factors: list[dict[str, float]], *,
           higher_is_worse: bool) -> dict[str, Any]:
    """The nominal value, the worst over the box and where (None, never settled, is the
    worst of all), and the median."""
    def rank(v: float | None) -> float:
        if v is None:
            return math.inf
        return v if higher_is_worse else -v

    worst = max(range(len(values)), key=lambda i: rank(values[i]))
    known = [v for v in values if v is not None]
    return {"nominal": values[0], "worst": values[worst], "worst_at": factors[worst],
            "worst_is": labels[worst], "median": float(np.median(known)) if known else None,
            "failed": sum(v is None for v in values)}


def summarise(run: RobustRun, labels: list[str], factors: list[dict[str, float]], plant: Plant) -> dict[str, Any]:
    """The worst case of each figure over the vectors (``factors``: where each lies)."""
    q1 = plant.q_names[plant.unactuated_index[0]]
    out = {
        f"largest_{q1}0": _worst(run.largest, labels, factors, higher_is_worse=False),
        "settle_s": _worst(run.settle_s, labels, factors, higher_is_worse=True),
        "rms_input_at_rest": _worst(run.rms_at_rest, labels, factors, higher_is_worse=True),
        "slowest_pole": _worst(run.slowest_pole, labels, factors, higher_is_worse=True),
    }
    out["slowest_pole"]["unstable_vectors"] = int(sum(p >= 0 for p in run.slowest_pole))
    if run.share[0] is not None:
        out["region_share"] = _worst(run.share, labels, factors, higher_is_worse=False)
        out["fell_share"] = _worst(run.fell, labels, factors, higher_is_worse=True)
    return out


def robust_certificate(plant: Plant, controllers: list[tuple[str, str, Any]], box: ParameterBox, *,
                       samples: int = 16, seed: int = 0, grid: Grid2D | None = None, dask: str | None = None,
                       progress: Callable[[str, int, int], None] | None = None) -> dict[str, Any]:
    """The worst case over ``box`` of each (label, kind, gains) controller, all on the same
    parameter vectors (on the Dask scheduler at ``dask`` if given); per-vector figures under
    ``per_vector`` and ``_runs`` (for the plot)."""
    grid = default_grid(plant) if grid is None else grid
    vectors, labels = box.vectors(plant, samples, seed)
    t0 = time.perf_counter()
    out: dict[str, Any] = {
        "plant": plant.name, "box": box.as_dict(), "box_text": box.describe(plant),
        "vectors": {"nominal": 1, "corners": labels.count("corner"), "samples": labels.count("sample"),
                    "seed": seed},
        "corners_in_box": 2 ** len(box.ranges),
        "scenario": digital_scenario(plant).describe(),
        "grid": grid.describe(plant) if grid is not None else None,
        "rest": f"{REST_COUNT} starts x {REST_S:g} s (RMS over the second half)",
        "controllers": {}, "_runs": {},
    }
    out["_factors"] = [factors_of(plant, box, v) for v in vectors]
    out["_labels"] = labels
    for label, kind, gains in controllers:
        def tick(done: int, total: int, label: str = label) -> None:
            if progress:
                progress(label, done, total)

        run = run_controller(plant, kind, gains, vectors, grid=grid, dask=dask, progress=tick)
        out["controllers"][label] = summarise(run, labels, out["_factors"], plant)
        out["_runs"][label] = run
    out["per_vector"] = [{"is": labels[i], "factors": out["_factors"][i],
                          **{label: {name: getattr(run, name)[i] for name in RobustRun.__dataclass_fields__}
                             for label, run in out["_runs"].items()}} for i in range(len(vectors))]
    out["seconds"] = round(time.perf_counter() - t0, 1)
    out["ran_on"] = f"the Dask scheduler at {dask}" if dask else "this process"
    return out


# What a robust certificate says of the box and the run, beside each controller's figures
SUMMARY_KEYS = ("box", "box_text", "vectors", "corners_in_box", "seconds", "ran_on", "scenario", "rest", "grid")


def about_the_box(result: dict[str, Any]) -> dict[str, Any]:
    """The part of :func:`robust_certificate`'s result that is the same for every controller."""
    return {k: result[k] for k in SUMMARY_KEYS if k in result}


def design_corners(plant: Plant, config: "TuneConfig", box: ParameterBox, count: int,
                   accel0: float) -> tuple[tuple[tuple[float, ...], ...], list[float]]:
    """The ``count`` corners of ``box`` where the LQR peer's starting design (Bryson's
    weights) scores worst on the search's objective, and those scores: the plants ``rtctl
    tune --robust`` scores every candidate of both searches on, besides the model (the
    same for the law and the peer)."""
    from dataclasses import replace

    from .evaluate import Evaluator
    from .families import LqrFamily

    sc = config.objective.scenario
    family = LqrFamily(plant, config.input_limit, 1.0 / sc.rate_hz, digital=sc.estimator is not None, accel0=accel0)
    kernel = load_kernel(plant, kind="lqr")
    corners = box.vectors(plant, samples=0)[0][1:]
    start = np.atleast_2d(family.start())
    scores = [Evaluator(kernel, family, replace(config, plant_params=(tuple(P),))).evaluate(start)[0].score
              for P in corners]
    order = np.argsort(scores, kind="stable")[:count]
    return tuple(tuple(float(v) for v in corners[i]) for i in order), [float(scores[i]) for i in order]
