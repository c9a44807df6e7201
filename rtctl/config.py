"""The rig configuration (TOML), validated at load with errors that name the key.

Every key has a default that suits the book's cart-pole rig; a file only says
what differs. Unknown keys are errors (a typo must not silently fall back to a
default). Example files: ``examples/rig-cartpole.toml``, ``examples/rig-crane.toml``.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field, fields, is_dataclass
from pathlib import Path
from typing import Any


class ConfigError(ValueError):
    """A configuration value that is missing, mistyped or out of range; names the key."""


def _rng(lo: float | None = None, hi: float | None = None, choices: tuple | None = None) -> dict:
    return {"lo": lo, "hi": hi, "choices": choices}


@dataclass(frozen=True)
class RigSection:
    plant: str = field(default="cartpole", metadata=_rng(choices=("cartpole", "crane")))
    node_id: int = field(default=0, metadata=_rng(0, 63))


@dataclass(frozen=True)
class TransportSection:
    kind: str = field(default="can", metadata=_rng(choices=("can", "serial")))
    interface: str = field(default="udp_multicast", metadata=_rng(choices=("udp_multicast", "socketcan", "virtual", "serial", "slcan", "pcan", "kvaser", "vector")))
    channel: str = "239.74.163.2"
    port: int = field(default=43113, metadata=_rng(1, 65535))
    bitrate: int = field(default=1_000_000, metadata=_rng(10_000, 8_000_000))
    device: str = "/dev/ttyUSB0"
    baudrate: int = field(default=1_000_000, metadata=_rng(9600, 12_000_000))
    can_log: str = ""   # python-can Logger file (.asc, .blf, .log = candump); "" = off
    allow_host_multicast: bool = False  # udp_multicast outside a private network namespace


@dataclass(frozen=True)
class LoopSection:
    rate_hz: float = field(default=1000.0, metadata=_rng(10.0, 5000.0))
    sensor_timeout_fraction: float = field(default=0.8, metadata=_rng(0.05, 0.95))
    overrun_policy: str = field(default="skip", metadata=_rng(choices=("skip", "late")))
    overrun_bucket_capacity: float = field(default=50.0, metadata=_rng(1.0, 1e6))
    overrun_bucket_leak: float = field(default=0.05, metadata=_rng(0.0, 1.0))
    wake: str = field(default="sleep", metadata=_rng(choices=("sleep", "spin")))
    spin_us: float = field(default=200.0, metadata=_rng(0.0, 5000.0))
    # With wake = "spin": run the cycle's compiled decision once on scratch copies when the
    # spinning starts, so its code and data are cache-warm when the SENSOR comes.
    rehearse: bool = True
    max_missed_sensors: int = field(default=10, metadata=_rng(1, 1000))
    # 0: SENSOR(k) answers SYNC(k) within the period. 1: the reply latency is about a period,
    # so cycle k acts on SENSOR(k-1), predicted one period on by the estimator.
    sensor_delay_cycles: int = field(default=0, metadata=_rng(0, 1))


@dataclass(frozen=True)
class RealtimeSection:
    sched_fifo_priority: int = field(default=0, metadata=_rng(0, 99))   # 0 = leave the scheduler alone
    cpu_affinity: tuple[int, ...] = ()
    mlockall: bool = False
    timer_slack_ns: int = field(default=0, metadata=_rng(0, 1_000_000))  # 0 = leave it
    gc: str = field(default="freeze", metadata=_rng(choices=("on", "freeze", "disable")))
    # PM QoS: forbid idle states slower to leave than this (0 = stay awake); -1 = leave it.
    cpu_dma_latency_us: int = field(default=-1, metadata=_rng(-1, 100_000))


@dataclass(frozen=True)
class ControllerSection:
    gains: str = "tuned"             # book | tuned | tuned-lqr | path of a controller file
    force_limit_n: float = field(default=6.0, metadata=_rng(0.1, 16.5))


@dataclass(frozen=True)
class EncoderSection:
    cart_counts_per_m: float = field(default=51200.0, metadata=_rng(100.0, 1e7))
    pend_counts_per_rev: int = field(default=2048, metadata=_rng(64, 1 << 20))
    pend_offset_counts: int = 0      # counts at the plant's theta = 0 (0: the driver zeroes there)
    cart_sign: int = field(default=1, metadata=_rng(choices=(1, -1)))
    pend_sign: int = field(default=1, metadata=_rng(choices=(1, -1)))


@dataclass(frozen=True)
class EstimatorSection:
    kind: str = field(default="kalman", metadata=_rng(choices=("kalman", "difference")))
    accel_noise: float = field(default=0.03, metadata=_rng(1e-4, 1e4))
    difference_filter_ms: float = field(default=10.0, metadata=_rng(0.0, 1000.0))


@dataclass(frozen=True)
class SafetySection:
    cart_soft_limit_m: float = field(default=0.42, metadata=_rng(0.01, 2.0))
    angle_window_rad: float = field(default=0.6, metadata=_rng(0.01, math.pi))
    catch_angle_rad: float = field(default=0.12, metadata=_rng(0.0, math.pi))
    catch_rate_rad_s: float = field(default=1.0, metadata=_rng(0.0, 100.0))
    catch_timeout_s: float = field(default=120.0, metadata=_rng(0.1, 1e6))


@dataclass(frozen=True)
class ReferenceSection:
    kind: str = field(default="setpoint", metadata=_rng(choices=("setpoint", "step", "square", "smooth")))
    setpoint_m: float = field(default=0.0, metadata=_rng(-1.0, 1.0))
    amplitude_m: float = field(default=0.1, metadata=_rng(0.0, 1.0))
    period_s: float = field(default=10.0, metadata=_rng(0.01, 1e6))
    start_s: float = field(default=0.0, metadata=_rng(0.0, 1e6))
    rate_limit_m_s: float = field(default=0.3, metadata=_rng(0.001, 10.0))


@dataclass(frozen=True)
class TelemetrySection:
    path: str = "telemetry"          # file stem: <path>.f64 (streamed), <path>.npz (on stop)
    ring_rows: int = field(default=1 << 16, metadata=_rng(1024, 1 << 24))
    mat: bool = False                # also write <path>.mat (scipy.io.savemat)


@dataclass(frozen=True)
class DaemonSection:
    socket: str = "/run/rtctl/rtctl.sock"
    socket_mode: int = field(default=0o660, metadata=_rng(0, 0o777))
    driver_watchdog_ms: float = field(default=20.0, metadata=_rng(1.0, 1000.0))


@dataclass(frozen=True)
class RigConfig:
    rig: RigSection = RigSection()
    transport: TransportSection = TransportSection()
    loop: LoopSection = LoopSection()
    realtime: RealtimeSection = RealtimeSection()
    controller: ControllerSection = ControllerSection()
    encoders: EncoderSection = EncoderSection()
    estimator: EstimatorSection = EstimatorSection()
    safety: SafetySection = SafetySection()
    reference: ReferenceSection = ReferenceSection()
    telemetry: TelemetrySection = TelemetrySection()
    daemon: DaemonSection = DaemonSection()

    @property
    def dt(self) -> float:
        return 1.0 / self.loop.rate_hz


def _coerce(key: str, value: Any, annotation: Any, meta: dict) -> Any:
    # annotations are strings here (from __future__ import annotations)
    if annotation is bool or annotation == "bool":
        if not isinstance(value, bool):
            raise ConfigError(f"{key} must be true or false, got {value!r}")
        return value
    if annotation in (int, "int"):
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{key} must be an integer, got {value!r}")
    elif annotation in (float, "float"):
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{key} must be a number, got {value!r}")
        value = float(value)
        if not math.isfinite(value):
            raise ConfigError(f"{key} must be finite")
    elif annotation in (str, "str"):
        if not isinstance(value, str):
            raise ConfigError(f"{key} must be a string, got {value!r}")
    elif annotation == "tuple[int, ...]":
        if not isinstance(value, list) or not all(isinstance(v, int) and not isinstance(v, bool) for v in value):
            raise ConfigError(f"{key} must be a list of integers, got {value!r}")
        return tuple(value)
    lo, hi, choices = meta.get("lo"), meta.get("hi"), meta.get("choices")
    if choices is not None and value not in choices:
        raise ConfigError(f"{key} must be one of {', '.join(map(repr, choices))}, got {value!r}")
    if lo is not None and value < lo or hi is not None and value > hi:
        raise ConfigError(f"{key} = {value!r} is out of range [{lo}, {hi}]")
    return value


def _section(cls: type, name: str, table: Any) -> Any:
    if not isinstance(table, dict):
        raise ConfigError(f"[{name}] must be a table")
    known = {f.name: f for f in fields(cls)}
    unknown = sorted(set(table) - set(known))
    if unknown:
        raise ConfigError(f"unknown key {name}.{unknown[0]} (known: {', '.join(known)})")
    values = {k: _coerce(f"{name}.{k}", v, known[k].type, dict(known[k].metadata)) for k, v in table.items()}
    return cls(**values)


def config_from_mapping(data: dict[str, Any]) -> RigConfig:
    """Validate a parsed TOML document into a :class:`RigConfig`."""
    sections = {f.name: f for f in fields(RigConfig)}
    unknown = sorted(set(data) - set(sections))
    if unknown:
        raise ConfigError(f"unknown section [{unknown[0]}] (known: {', '.join(sections)})")
    built = {}
    for name, f in sections.items():
        cls = type(f.default)
        assert is_dataclass(cls)
        built[name] = _section(cls, name, data.get(name, {}))
    cfg = RigConfig(**built)
    if cfg.safety.cart_soft_limit_m <= cfg.reference.amplitude_m and cfg.reference.kind != "setpoint":
        raise ConfigError("reference.amplitude_m must be inside safety.cart_soft_limit_m")
    if abs(cfg.reference.setpoint_m) >= cfg.safety.cart_soft_limit_m:
        raise ConfigError("reference.setpoint_m must be inside safety.cart_soft_limit_m")
    return cfg


def load_config(path: str | Path) -> RigConfig:
    """Read and validate a rig configuration file."""
    p = Path(path)
    if not p.is_file():
        raise ConfigError(f"config file {str(p)!r} not found")
    try:
        data = tomllib.loads(p.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{p}: not valid TOML: {exc}") from None
    return config_from_mapping(data)


def describe_defaults() -> str:
    """Every key with its default and range: for ``--help`` and docs."""
    lines = []
    for f in fields(RigConfig):
        lines.append(f"[{f.name}]")
        for g in fields(type(f.default)):
            meta = dict(g.metadata)
            rng = (f" one of {meta['choices']}" if meta.get("choices") else
                   f" in [{meta.get('lo')}, {meta.get('hi')}]" if meta.get("lo") is not None else "")
            lines.append(f"  {g.name} = {getattr(f.default, g.name)!r}{rng}")
    return "\n".join(lines)


def check_setpoint(cfg: RigConfig, x: float) -> float:
    """A cart set point the supervisor will accept, else ConfigError naming the limit."""
    if not math.isfinite(x) or abs(x) >= cfg.safety.cart_soft_limit_m:
        raise ConfigError(f"set point x = {x!r} m is outside the soft limits +-{cfg.safety.cart_soft_limit_m} m")
    return float(x)

