"""Controller gains: the block backstepping law's (the book's, tuned, or from a file)
and the LQR peer's, and the TOML controller file that carries either.

A controller file (written by ``rtctl tune``, or by hand)::

    [controller]
    kind = "backstepping"   # or "chain", "lqr", "lqr-chain"; a file with only [gains] is backstepping
    plant = "cartpole"

    [gains]                 # for kind = "backstepping"
    plant = "cartpole"      # optional; checked against the plant when given
    K1 = [[1.0]]            # n2 rows of n1 values
    K2 = [[1.0]]            # or K = [[...]] for the book's K1 = K2 = K
    c1 = 10.0
    c2 = 10.0
    lambda = 0.001
    sat = [0.0]             # optional: 1/width of the saturation of q2 - r in z1 (0: linear)
    hsat = [0.0]            # optional: 1/bound of the saturation of h = K1 q1 + K2 (p1 - g p2) in
                            # z1 (0: linear): the actuated coordinate is asked at most 1/hsat

    [[stage]]               # for kind = "chain": two or more, the last holds the equilibrium;
    K1 = [[...]]            # each as [gains] plus its certified region V = e^T P e <= rho
    K2 = [[...]]            # (e = x - x_ref; the first stage's region is everywhere),
    c1 = ...                # and optionally psi_min (its |det psi| bound)
    rho = 0.5
    P = [[...]]             # 2n rows of 2n values
    # controller.hysteresis = 1.2: a stage keeps control while V <= 1.2 rho

    [lqr]                   # for kind = "lqr": tau = tau_eq - K (x - x_ref)
    K = [[...]]             # m rows of 2n values (state order: q then p)

    [[stage]]               # for kind = "lqr-chain": a chain of LQRs, switched as a chain of
    K = [[...]]             # laws is; each stage's K, rho and P

    [estimator]             # optional: the Kalman filter the design assumed; the runtime
    accel_noise = 0.03      # runs it unless the rig configuration sets estimator.accel_noise

    [certificate]           # what rtctl tune found; informative, not read back

Errors name the key and what was expected.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from plants.base import Plant

from .layout import KernelLayout


class GainsError(ValueError):
    """A gains file or value that does not fit the plant."""


@dataclass(frozen=True)
class Gains:
    """K1, K2 (n2 x n1), c1, c2, lambda; ``source`` says where they came from."""

    K1: tuple[tuple[float, ...], ...]
    K2: tuple[tuple[float, ...], ...]
    c1: float
    c2: float
    lam: float
    source: str = ""
    sat: tuple[float, ...] = ()   # 1/width of sigma(q2 - r) per actuated coordinate; () = all 0
    hsat: tuple[float, ...] = ()  # 1/bound of s(h), h = K1 q1 + K2 (p1 - g p2), per actuated coordinate
    gamma: float = 1.0            # the weight of z1 in V: z2' = -gamma z1 - c2 z2 (the book: 1)
    accel_noise: float | None = None  # the Kalman filter's acceleration noise the design assumed

    def sat_values(self, n2: int) -> tuple[float, ...]:
        return tuple(self.sat) if self.sat else (0.0,) * n2

    def hsat_values(self, n2: int) -> tuple[float, ...]:
        return tuple(self.hsat) if self.hsat else (0.0,) * n2

    @staticmethod
    def book(plant: Plant) -> "Gains":
        """The case study's gains in this law (K1 = K2 = the book's K)."""
        bg = plant.book_gains
        return Gains(K1=bg.K, K2=bg.K, c1=bg.c1, c2=bg.c2, lam=bg.lam, source=f"book: {bg.source}")

    def check(self, plant: Plant) -> "Gains":
        """Raise :class:`GainsError` unless the shapes fit ``plant`` and values are finite."""
        for key, K in (("K1", self.K1), ("K2", self.K2)):
            if len(K) != plant.n2 or any(len(row) != plant.n1 for row in K):
                raise GainsError(f"{key} must be {plant.n2} rows of {plant.n1} values for {plant.name}")
            if not all(math.isfinite(v) for row in K for v in row):
                raise GainsError(f"{key} must be finite")
        for key, v in (("c1", self.c1), ("c2", self.c2), ("lambda", self.lam)):
            if not math.isfinite(v):
                raise GainsError(f"{key} must be finite, got {v!r}")
        if not (math.isfinite(self.gamma) and self.gamma > 0):
            raise GainsError(f"gamma must be a finite number > 0 (the book's law: 1), got {self.gamma!r}")
        for key, values in (("sat", self.sat), ("hsat", self.hsat)):
            if values and (len(values) != plant.n2 or not all(math.isfinite(v) and v >= 0 for v in values)):
                count = "one finite value" if plant.n2 == 1 else f"{plant.n2} finite values"
                raise GainsError(f"{key} must be {count} >= 0 (one per actuated coordinate of {plant.name}),"
                                 f" got {list(values)}")
        return self

    def write_into(self, layout: KernelLayout, buf: np.ndarray) -> None:
        buf[layout.slice("K1")] = np.asarray(self.K1, dtype=np.float64).ravel()
        buf[layout.slice("K2")] = np.asarray(self.K2, dtype=np.float64).ravel()
        buf[layout.offset("c1")] = self.c1
        buf[layout.offset("c2")] = self.c2
        buf[layout.offset("lam")] = self.lam
        buf[layout.offset("gam")] = self.gamma
        buf[layout.slice("sat")] = self.sat_values(layout.n2)
        buf[layout.slice("hsat")] = self.hsat_values(layout.n2)
        buf[layout.offset("stages")] = 0.0

    def as_dict(self) -> dict[str, Any]:
        d = {"K1": [list(r) for r in self.K1], "K2": [list(r) for r in self.K2],
             "c1": self.c1, "c2": self.c2, "lambda": self.lam, "source": self.source}
        if any(self.sat):
            d["sat"] = list(self.sat)
        if any(self.hsat):
            d["hsat"] = list(self.hsat)
        if self.gamma != 1.0:
            d["gamma"] = self.gamma
        return d


def _check_chain(plant: Plant, stages: tuple, hysteresis: float) -> None:
    """Raise :class:`GainsError` unless a chain (of laws or of LQRs) fits ``plant``: its stage
    count, each stage's gains, P and rho, and the hysteresis."""
    from .layout import MAX_STAGES

    if not 1 <= len(stages) <= MAX_STAGES:
        raise GainsError(f"a chain has 1 to {MAX_STAGES} stages, got {len(stages)}")
    nx = 2 * plant.n
    for i, st in enumerate(stages):
        try:
            st.gains.check(plant)
        except ValueError as exc:  # a GainsError, or an LQR's shape error
            raise GainsError(f"stage {i + 1}: {exc}") from None
        if len(st.P) != nx or any(len(r) != nx for r in st.P):
            raise GainsError(f"stage {i + 1}: P must be {nx} rows of {nx} values")
        if not (st.rho > 0) or math.isnan(st.rho):
            raise GainsError(f"stage {i + 1}: rho must be > 0")
    if not (hysteresis >= 1.0 and math.isfinite(hysteresis)):
        raise GainsError("controller.hysteresis must be >= 1")


def _write_regions(layout: KernelLayout, buf: np.ndarray, stages: tuple, hysteresis: float) -> None:
    """A chain's regions (each stage's rho and P; the first's is everywhere), its stage count,
    no stage in control yet, and the hysteresis, into the buffer."""
    o = layout.stage_offset
    for i, st in enumerate(stages):
        buf[o(i, "rho")] = np.inf if i == 0 else st.rho
        buf[o(i, "P"):o(i, "P") + 4 * layout.n ** 2] = np.asarray(st.P, dtype=np.float64).ravel()
    buf[layout.offset("stages")] = float(len(stages))
    buf[layout.offset("active")] = -1.0
    buf[layout.offset("hysteresis")] = hysteresis


@dataclass(frozen=True)
class Stage:
    """One law of a chain and its certified region ``e^T P e <= rho`` (e = x - x_ref)."""

    gains: Gains
    rho: float
    P: tuple[tuple[float, ...], ...]
    psi_min: float = 0.0

    def as_dict(self) -> dict[str, Any]:
        return {**self.gains.as_dict(), "rho": self.rho, "P": [list(r) for r in self.P], "psi_min": self.psi_min}


@dataclass(frozen=True)
class ChainGains:
    """A chain of block backstepping laws (sequential composition): the last stage holds
    the equilibrium, each earlier one brings the state into a later one's region."""

    stages: tuple[Stage, ...]
    hysteresis: float = 1.2
    source: str = ""
    accel_noise: float | None = None  # the Kalman filter's acceleration noise the design assumed

    @property
    def final(self) -> Gains:
        return self.stages[-1].gains

    def check(self, plant: Plant) -> "ChainGains":
        _check_chain(plant, self.stages, self.hysteresis)
        return self

    def write_into(self, layout: KernelLayout, buf: np.ndarray) -> None:
        self.final.write_into(layout, buf)  # the law's slots start as the final stage's
        for i, st in enumerate(self.stages):
            g = st.gains
            o = layout.stage_offset
            k = layout.n2 * layout.n1
            buf[o(i, "K1"):o(i, "K1") + k] = np.asarray(g.K1, dtype=np.float64).ravel()
            buf[o(i, "K2"):o(i, "K2") + k] = np.asarray(g.K2, dtype=np.float64).ravel()
            buf[o(i, "c1")], buf[o(i, "c2")], buf[o(i, "lam")], buf[o(i, "gam")] = g.c1, g.c2, g.lam, g.gamma
            buf[o(i, "sat"):o(i, "sat") + layout.n2] = g.sat_values(layout.n2)
            buf[o(i, "hsat"):o(i, "hsat") + layout.n2] = g.hsat_values(layout.n2)
            buf[o(i, "psi_min")] = st.psi_min
        _write_regions(layout, buf, self.stages, self.hysteresis)

    def as_dict(self) -> dict[str, Any]:
        return {**self.final.as_dict(), "kind": "chain", "hysteresis": self.hysteresis, "source": self.source,
                "stages": [st.as_dict() for st in self.stages]}


@dataclass(frozen=True)
class LqrGains:
    """State feedback ``K`` (m x 2n) and how it was obtained."""

    K: tuple[tuple[float, ...], ...]
    rho: float = 1.0
    source: str = ""
    Q: tuple[float, ...] = ()     # the diagonal of Q it was designed with (informative)
    accel_noise: float | None = None  # the Kalman filter's acceleration noise the design assumed

    def check(self, plant: Plant) -> "LqrGains":
        m, nx = len(plant.input_names), 2 * plant.n
        if len(self.K) != m or any(len(r) != nx for r in self.K):
            raise ValueError(f"LQR K must be {m} rows of {nx} values for {plant.name}")
        if not np.all(np.isfinite(np.asarray(self.K, dtype=float))):
            raise ValueError("LQR K must be finite")
        return self

    def write_into(self, layout: KernelLayout, buf: np.ndarray) -> None:
        buf[layout.slice("K_lqr")] = np.asarray(self.K, dtype=np.float64).ravel()
        buf[layout.offset("stages")] = 0.0

    def as_dict(self) -> dict[str, Any]:
        d = {"kind": "lqr", "K": [list(r) for r in self.K], "rho": self.rho, "source": self.source}
        if self.Q:
            d["Q"] = list(self.Q)
        return d


@dataclass(frozen=True)
class LqrStage:
    """One LQR of a chain and its certified region ``e^T P e <= rho`` (e = x - x_ref)."""

    gains: LqrGains
    rho: float
    P: tuple[tuple[float, ...], ...]

    def as_dict(self) -> dict[str, Any]:
        return {"K": [list(r) for r in self.gains.K], "rho": self.rho, "P": [list(r) for r in self.P]}


@dataclass(frozen=True)
class LqrChainGains:
    """A chain of LQRs, switched as the law's chain is: the peer given the law's structure
    (a front for reach, a stage for rest). ``K`` is the last stage's, the one at rest."""

    stages: tuple[LqrStage, ...]
    hysteresis: float = 1.2
    source: str = ""
    accel_noise: float | None = None  # the Kalman filter's acceleration noise the design assumed

    @property
    def final(self) -> LqrGains:
        return self.stages[-1].gains

    @property
    def K(self) -> tuple[tuple[float, ...], ...]:
        return self.final.K

    def check(self, plant: Plant) -> "LqrChainGains":
        _check_chain(plant, self.stages, self.hysteresis)
        return self

    def write_into(self, layout: KernelLayout, buf: np.ndarray) -> None:
        self.final.write_into(layout, buf)  # the gain's slots start as the final stage's
        o = layout.stage_offset
        for i, st in enumerate(self.stages):
            buf[o(i, "K"):o(i, "K") + layout.m * 2 * layout.n] = np.asarray(st.gains.K, dtype=np.float64).ravel()
        _write_regions(layout, buf, self.stages, self.hysteresis)

    def as_dict(self) -> dict[str, Any]:
        return {**self.final.as_dict(), "kind": "lqr-chain", "hysteresis": self.hysteresis, "source": self.source,
                "stages": [st.as_dict() for st in self.stages]}


ControllerSpec = tuple[str, "Gains | LqrGains | ChainGains | LqrChainGains"]


def _matrix(table: Mapping[str, Any], key: str, where: str = "gains.") -> tuple[tuple[float, ...], ...]:
    value = table[key]
    if isinstance(value, (int, float)):
        value = [[value]]
    if not isinstance(value, list) or not all(isinstance(r, list) for r in value):
        raise GainsError(f"{where}{key} must be a list of rows, e.g. [[1.0]]")
    try:
        return tuple(tuple(float(v) for v in row) for row in value)
    except (TypeError, ValueError) as exc:
        raise GainsError(f"{where}{key} must hold numbers: {exc}") from None


GAINS_KEYS = frozenset({"K", "K1", "K2", "c1", "c2", "lambda", "gamma", "sat", "hsat", "source", "plant"})
STAGE_KEYS = GAINS_KEYS | {"rho", "P", "psi_min"}


def gains_from_mapping(table: Mapping[str, Any], plant: Plant, source: str = "", where: str = "gains.",
                       known_keys: frozenset[str] = GAINS_KEYS) -> Gains:
    """Gains from the ``[gains]`` table of a file (already parsed); ``where`` prefixes the keys
    an error names (``"gains."``; a chain's stage tables pass ``""``, their caller names the stage)."""
    unknown = sorted(set(table) - known_keys)
    if unknown:  # a misspelt key would otherwise be a default silently (hsta: a linear h)
        table_name = f"{where.rstrip('.')}: " if where else ""
        raise GainsError(f"{table_name}unknown key {unknown[0]!r} (known: {', '.join(sorted(known_keys))})")
    if "plant" in table and table["plant"] != plant.name:
        raise GainsError(f"{where}plant is {table['plant']!r} but the plant is {plant.name!r}")
    if "K" in table and ("K1" in table or "K2" in table):
        raise GainsError(f"give either {where}K or {where}K1 and {where}K2, not both")
    if "K" in table:
        K1 = K2 = _matrix(table, "K", where)
    else:
        missing = [k for k in ("K1", "K2") if k not in table]
        if missing:
            raise GainsError(f"missing {where}{missing[0]} (or give {where}K for K1 = K2)")
        K1, K2 = _matrix(table, "K1", where), _matrix(table, "K2", where)
    scalars = {}
    for key in ("c1", "c2", "lambda"):
        if key not in table:
            raise GainsError(f"missing {where}{key}")
        try:
            scalars[key] = float(table[key])
        except (TypeError, ValueError):
            raise GainsError(f"{where}{key} must be a number, got {table[key]!r}") from None
    try:
        gamma = float(table.get("gamma", 1.0))
    except (TypeError, ValueError):
        raise GainsError(f"{where}gamma must be a number, got {table['gamma']!r}") from None
    gains = Gains(K1=K1, K2=K2, c1=scalars["c1"], c2=scalars["c2"], lam=scalars["lambda"], source=source,
                  sat=_vector(table, "sat", where), hsat=_vector(table, "hsat", where), gamma=gamma)
    try:
        return gains.check(plant)
    except GainsError as exc:  # check() names the bare key: say which table it is in
        raise GainsError(f"{where}{exc}") from None


def _vector(table: Mapping[str, Any], key: str, where: str = "gains.") -> tuple[float, ...]:
    """An optional per-actuated-coordinate list (a single number for one); () when absent."""
    if key not in table:
        return ()
    value = table[key]
    value = [value] if isinstance(value, (int, float)) else value
    try:
        return tuple(float(v) for v in value)
    except (TypeError, ValueError):
        raise GainsError(f"{where}{key} must be a list of numbers, got {table[key]!r}") from None


def _stage_tables(data: Mapping[str, Any], source: str, kind: str) -> list[dict]:
    """A chain file's ``[[stage]]`` tables (at least one), or :class:`GainsError`."""
    tables = data.get("stage")
    if not isinstance(tables, list) or not tables or not all(isinstance(t, dict) for t in tables):
        raise GainsError(f"{source}: kind = '{kind}' needs [[stage]] tables")
    return tables


def _hysteresis_of(data: Mapping[str, Any], source: str) -> float:
    """A chain file's ``controller.hysteresis`` (1.2 when absent), or :class:`GainsError`."""
    try:
        return float(data.get("controller", {}).get("hysteresis", 1.2))
    except (TypeError, ValueError):
        raise GainsError(f"{source}: controller.hysteresis must be a number") from None


def chain_from_mapping(data: Mapping[str, Any], plant: Plant, source: str = "") -> ChainGains:
    """A chain from a parsed file: ``[[stage]]`` tables (and ``controller.hysteresis``)."""
    stages_data = _stage_tables(data, source, "chain")
    stages = []
    for i, table in enumerate(stages_data):
        try:
            gains = gains_from_mapping(table, plant, source=source, where="", known_keys=STAGE_KEYS)
        except GainsError as exc:
            raise GainsError(f"{source}: stage {i + 1}: {exc}") from None
        try:
            rho = float(table.get("rho", math.inf))
            P = _matrix(table, "P", "") if "P" in table else tuple(tuple(0.0 for _ in range(2 * plant.n))
                                                                  for _ in range(2 * plant.n))
            psi_min = float(table.get("psi_min", 0.0))
        except (TypeError, ValueError, GainsError) as exc:
            raise GainsError(f"{source}: stage {i + 1}: {exc}") from None
        stages.append(Stage(gains=gains, rho=rho, P=P, psi_min=psi_min))
    hysteresis = _hysteresis_of(data, source)
    return ChainGains(stages=tuple(stages), hysteresis=hysteresis, source=source).check(plant)


def lqr_chain_from_mapping(data: Mapping[str, Any], plant: Plant, source: str = "") -> LqrChainGains:
    """A chain of LQRs from a parsed file: ``[[stage]]`` tables of K, rho and P (and
    ``controller.hysteresis``)."""
    stages_data = _stage_tables(data, source, "lqr-chain")
    stages = []
    for i, table in enumerate(stages_data):
        unknown = sorted(set(table) - {"K", "rho", "P"})
        if unknown or "K" not in table:
            why = f"unknown key {unknown[0]!r} (known: K, P, rho)" if unknown else "missing K"
            raise GainsError(f"{source}: stage {i + 1}: {why}")
        try:
            gains = LqrGains(K=_matrix(table, "K", ""), source=source)
            rho = float(table.get("rho", math.inf))
            P = _matrix(table, "P", "") if "P" in table else tuple(tuple(0.0 for _ in range(2 * plant.n))
                                                                  for _ in range(2 * plant.n))
        except (TypeError, ValueError) as exc:
            raise GainsError(f"{source}: stage {i + 1}: {exc}") from None
        stages.append(LqrStage(gains=gains, rho=rho, P=P))
    hysteresis = _hysteresis_of(data, source)
    return LqrChainGains(stages=tuple(stages), hysteresis=hysteresis, source=source).check(plant)


TUNED_DIR = Path(__file__).parent.parent / "tuned"


def tuned_path(plant: Plant) -> Path:
    """Where the gains ``rtctl tune`` found for ``plant`` ship with the package."""
    return TUNED_DIR / f"{plant.name}.toml"


def load_controller(spec: str, plant: Plant) -> ControllerSpec:
    """``"book"``, ``"tuned"`` (the shipped tuned gains), ``"tuned-lqr"`` or a controller file.

    Returns ``(kind, gains)`` with kind ``"backstepping"`` (the gains a :class:`Gains` or,
    for a file of kind "chain", a :class:`ChainGains`: the same kernel runs both) or ``"lqr"``."""
    if spec == "book":
        return "backstepping", Gains.book(plant)
    if spec in ("tuned", "tuned-lqr"):
        path = tuned_path(plant) if spec == "tuned" else TUNED_DIR / f"{plant.name}-lqr.toml"
        if not path.is_file():
            raise GainsError(f"no {spec} gains ship for {plant.name} (run: rtctl tune {plant.name}"
                             f"{' --lqr' if spec == 'tuned-lqr' else ''} --out FILE)")
        return load_controller(str(path), plant)
    path = Path(spec)
    if not path.is_file():
        raise GainsError(f"gains file {spec!r} not found (or use 'book', 'tuned', 'tuned-lqr')")
    try:
        data = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise GainsError(f"{spec}: not valid TOML: {exc}") from None
    controller = data.get("controller", {})
    if not isinstance(controller, dict):
        raise GainsError(f"{spec}: [controller] must be a table")
    kind, gains = _controller_from(data, controller, spec, path, plant)
    est = data.get("estimator")
    if est is not None:
        if not isinstance(est, dict) or "accel_noise" not in est:
            raise GainsError(f"{spec}: [estimator] needs accel_noise")
        try:
            accel = float(est["accel_noise"])
        except (TypeError, ValueError):
            raise GainsError(f"{spec}: estimator.accel_noise must be a number") from None
        if not accel > 0:
            raise GainsError(f"{spec}: estimator.accel_noise must be > 0")
        import dataclasses

        gains = dataclasses.replace(gains, accel_noise=accel)
    return kind, gains


def _controller_from(data: Mapping[str, Any], controller: Mapping[str, Any], spec: str, path: Path,
                     plant: Plant) -> ControllerSpec:
    kind = controller.get("kind", "backstepping")
    if controller.get("plant", plant.name) != plant.name:
        raise GainsError(f"{spec}: controller.plant is {controller['plant']!r} but the plant is {plant.name!r}")
    if kind == "lqr":
        table = data.get("lqr")
        if not isinstance(table, dict) or "K" not in table:
            raise GainsError(f"{spec}: kind = 'lqr' needs an [lqr] table with K")
        try:
            gains = LqrGains(K=_matrix(table, "K"), rho=float(table.get("rho", 1.0)), source=str(path)).check(plant)
        except ValueError as exc:
            raise GainsError(f"{spec}: lqr.K: {exc}") from None
        return "lqr", gains
    if kind == "chain":
        return "backstepping", chain_from_mapping(data, plant, source=str(path))
    if kind == "lqr-chain":
        return "lqr", lqr_chain_from_mapping(data, plant, source=str(path))
    if kind != "backstepping":
        raise GainsError(f"{spec}: controller.kind must be 'backstepping', 'chain', 'lqr' or 'lqr-chain', "
                         f"not {kind!r}")
    if "gains" not in data or not isinstance(data["gains"], dict):
        raise GainsError(f"{spec}: no [gains] table")
    try:
        return "backstepping", gains_from_mapping(data["gains"], plant, source=str(path))
    except GainsError as exc:
        raise GainsError(f"{spec}: {exc}") from None


def jsonable(value: Any) -> Any:
    """Complex numbers as [re, im], numpy scalars and arrays as Python values, None dropped for TOML."""
    if isinstance(value, dict):
        return {k: jsonable(v) for k, v in value.items() if v is not None}
    if isinstance(value, (list, tuple, np.ndarray)):
        return [("none" if v is None else jsonable(v)) for v in value]  # TOML has no null
    if isinstance(value, (complex, np.complexfloating)):
        return [float(value.real), float(value.imag)]
    if isinstance(value, np.generic):
        return value.item()
    return value


def _gains_table(g: Gains) -> dict[str, Any]:
    d = g.as_dict()
    table = {"K1": d["K1"], "K2": d["K2"], "c1": d["c1"], "c2": d["c2"], "lambda": d["lambda"]}
    for key in ("gamma", "sat", "hsat"):
        if key in d:
            table[key] = d[key]
    return table


def write_controller_file(path: str | Path, plant: Plant, kind: str,
                          gains: "Gains | LqrGains | ChainGains | LqrChainGains",
                          certificate: Mapping[str, Any] | None = None,
                          extra: Mapping[str, Any] | None = None) -> None:
    """Write a controller file that :func:`load_controller` reads back (``extra``: more
    tables, e.g. the estimator the design assumed)."""
    import tomli_w

    doc: dict[str, Any] = {"controller": {"kind": kind, "plant": plant.name}}
    if isinstance(gains, LqrChainGains):
        doc["controller"] = {"kind": "lqr-chain", "plant": plant.name, "hysteresis": gains.hysteresis}
        doc["stage"] = [st.as_dict() for st in gains.stages]
    elif kind == "lqr":
        doc["lqr"] = {"K": [list(r) for r in gains.K], "rho": gains.rho}  # type: ignore[union-attr]
    elif isinstance(gains, ChainGains):
        doc["controller"] = {"kind": "chain", "plant": plant.name, "hysteresis": gains.hysteresis}
        doc["stage"] = [{**_gains_table(st.gains), "rho": st.rho, "P": [list(r) for r in st.P],
                         "psi_min": st.psi_min} for st in gains.stages]
    else:
        doc["gains"] = _gains_table(gains)  # type: ignore[arg-type]
    if getattr(gains, "accel_noise", None) is not None:
        doc["estimator"] = {"accel_noise": float(gains.accel_noise)}  # type: ignore[arg-type]
    for key, table in (extra or {}).items():
        doc[key] = dict(table)
    if certificate:
        doc["certificate"] = jsonable(dict(certificate))
    Path(path).write_text(tomli_w.dumps(jsonable(doc)))
