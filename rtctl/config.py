"""The rig configuration (TOML), validated at load with errors that name the key.

Every key has a default that suits the book's cart-pole rig; a file only says
what differs. Unknown keys are errors (a typo must not silently fall back to a
default). Example files: ``examples/rig-cartpole.toml``, ``examples/rig-crane.toml``.
"""

from __future__ import annotations

import math
import os
import tomllib
from dataclasses import dataclass, field, fields, is_dataclass, replace
from pathlib import Path
from typing import Any

import plants
from firmware_protocol.driver_rules import MOTOR_FORCE_LIMIT_N

# The plants a rig of two encoders and one motor can run (the wire's SENSOR has two counts,
# COMMAND one input): rtctl.runtime.rig_model maps their coordinates onto the channels.
RUNTIME_PLANTS: tuple[str, ...] = tuple(
    name for name in plants.NAMES if plants.get(name).n == 2 and len(plants.get(name).input_names) == 1)


class ConfigError(ValueError):
    """A configuration value that is missing, mistyped or out of range; names the key."""


def _key(default: Any = None, *, lo: float | None = None, hi: float | None = None, choices: tuple | None = None,
         doc: str = "", unit: str = "", octal: bool = False, default_factory: Any = None) -> Any:
    """A config key: its default, range or choices, one-line description and unit."""
    meta = {"lo": lo, "hi": hi, "choices": choices, "doc": doc, "unit": unit, "octal": octal}
    if default_factory is not None:
        return field(default_factory=default_factory, metadata=meta)
    return field(default=default, metadata=meta)


@dataclass(frozen=True)
class RigSection:
    plant: str = _key("cartpole", choices=RUNTIME_PLANTS,
                      doc="the plant the rig runs (plants/): two coordinates, one input")
    node_id: int = _key(0, lo=0, hi=63, doc="the motor driver's node id on the bus")


@dataclass(frozen=True)
class TransportSection:
    kind: str = _key("can", choices=("can", "serial"), doc="CAN (python-can) or serial (pyserial)")
    interface: str = _key("udp_multicast", choices=("udp_multicast", "socketcan", "virtual", "serial", "slcan", "pcan",
                                                    "kvaser", "vector"),
                          doc="python-can interface; udp_multicast only inside a private network namespace")
    channel: str = _key("239.74.163.2", doc="python-can channel: can0 / vcan0 for socketcan, the multicast group")
    port: int = _key(43113, lo=1, hi=65535, doc="udp_multicast port")
    bitrate: int = _key(1_000_000, lo=10_000, hi=8_000_000, unit="bit/s", doc="CAN bit rate (1 Mbit/s at 2 kHz)")
    device: str = _key("/dev/ttyUSB0", doc="serial device (a USB-serial adapter, or the HIL rig's pty)")
    baudrate: int = _key(1_000_000, lo=9600, hi=12_000_000, unit="baud", doc="serial speed (460800 at least at 1 kHz)")
    can_log: str = _key("", doc="python-can Logger file of every frame (.asc, .blf, .log = candump); '' = off")


@dataclass(frozen=True)
class LoopSection:
    rate_hz: float = _key(1000.0, lo=10.0, hi=5000.0, unit="Hz", doc="control rate")
    pacing: str = _key("realtime", choices=("realtime", "lockstep"),
                       doc="realtime: a cycle per deadline; lockstep: cycles back to back, for a lockstep HIL bench "
                           "only (its rig time advances one period per SYNC)")
    sensor_timeout_fraction: float = _key(0.8, lo=0.05, hi=0.95, unit="periods",
                                          doc="how long after SYNC the loop waits for the SENSOR it needs")
    lockstep_timeout_s: float = _key(0.5, lo=0.001, hi=10.0, unit="s",
                                     doc="lockstep pacing: the SENSOR wait (longer than any stall of the machine)")
    overrun_policy: str = _key("skip", choices=("skip", "late"),
                               doc="a cycle that ended after the next deadline: skip the missed deadlines, or run late")
    overrun_bucket_capacity: float = _key(50.0, lo=1.0, hi=1e6, unit="overruns",
                                          doc="leaky bucket of overruns: full = the loop cannot hold its rate (trip)")
    overrun_bucket_leak: float = _key(0.05, lo=0.0, hi=1.0, unit="per cycle", doc="what leaks out of the bucket")
    wake: str = _key("sleep", choices=("sleep", "spin"),
                     doc="sleep: clock_nanosleep to the deadline; spin: sleep until spin_us before it, then spin")
    spin_us: float = _key(200.0, lo=0.0, hi=5000.0, unit="us", doc="wake = spin: how long before the deadline to spin")
    rehearse: bool = _key(True, doc="wake = spin: run the cycle's compiled call on scratch copies while spinning, "
                                    "so it is cache-warm when the SENSOR comes")
    max_missed_sensors: int = _key(10, lo=1, hi=1000, unit="cycles",
                                   doc="cycles in a row without a new SENSOR before the loop trips")
    sensor_delay_cycles: int = _key(0, lo=0, hi=20, unit="cycles",
                                    doc="how old a SENSOR the loop waits for: 0 = SENSOR(k) in cycle k; 1 = SENSOR(k-1) "
                                        "(reply latency about a period), predicted to now by the estimator")


@dataclass(frozen=True)
class RealtimeSection:
    sched_fifo_priority: int = _key(0, lo=0, hi=99, doc="SCHED_FIFO priority of the loop thread; 0 = leave the scheduler")
    cpu_affinity: tuple[int, ...] = _key((), doc="CPUs of the loop thread, e.g. [1]; [] = leave it")
    mlockall: bool = _key(False, doc="lock the process's memory (no page fault in a cycle)")
    timer_slack_ns: int = _key(0, lo=0, hi=1_000_000, unit="ns", doc="the loop thread's timer slack; 0 = leave it")
    gc: str = _key("freeze", choices=("on", "freeze", "disable"),
                   doc="the garbage collector while the loop runs")
    cpu_dma_latency_us: int = _key(-1, lo=-1, hi=100_000, unit="us",
                                   doc="PM QoS: forbid idle states slower to leave than this (0 = stay awake); -1 = leave it")


@dataclass(frozen=True)
class ControllerSection:
    gains: str = _key("tuned", doc="book | tuned | tuned-lqr | path of a controller file from rtctl tune "
                                   "(relative to this config file)")
    force_limit_n: float = _key(0.0, lo=0.0, hi=MOTOR_FORCE_LIMIT_N, unit="N or N m",
                                doc="the input clamp (the law's and the driver's SET_LIMITS); 0 = the plant's "
                                    "own (the book's rig: 6 N), else the motor's")


@dataclass(frozen=True)
class EncoderSection:
    cart_counts_per_m: float = _key(51200.0, lo=100.0, hi=1e7, unit="counts/m", doc="cart encoder scale")
    pend_counts_per_rev: int = _key(2048, lo=64, hi=1 << 20, unit="counts/rev", doc="pendulum encoder scale")
    pend_offset_counts: int = _key(0, doc="pendulum counts at the plant's theta = 0 (0: the driver zeroes there)")
    cart_sign: int = _key(1, choices=(1, -1), doc="-1 if the cart encoder counts against positive force")
    pend_sign: int = _key(1, choices=(1, -1), doc="-1 if the pendulum encoder counts clockwise")


DEFAULT_ACCEL_NOISE = 0.03  # the Kalman filter's, for a controller file that names none (the book's gains)
MIN_ACCEL_NOISE = 1e-4      # the smallest a configuration may set


@dataclass(frozen=True)
class EstimatorSection:
    kind: str = _key("kalman", choices=("kalman", "difference"), doc="what the law sees: the Kalman filter, or "
                                                                     "filtered differences of the counts")
    accel_noise: float = _key(0.0, lo=0.0, hi=1e4, unit="units/s^2",
                              doc="Kalman process noise: larger trusts the encoders more; 0: the controller "
                                  "file's own [estimator] (what its certificate was computed with), else "
                                  f"{DEFAULT_ACCEL_NOISE:g}")
    difference_filter_ms: float = _key(10.0, lo=0.0, hi=1000.0, unit="ms", doc="kind = difference: the velocity filter")


def accel_noise_for(cfg: "RigConfig", controller_accel: float | None) -> float:
    """The acceleration noise the loop's Kalman filter runs with: the configuration's when
    it names one, else the controller file's, else the default."""
    if cfg.estimator.accel_noise > 0.0:
        return float(cfg.estimator.accel_noise)
    return float(controller_accel) if controller_accel else DEFAULT_ACCEL_NOISE


@dataclass(frozen=True)
class SafetySection:
    cart_soft_limit_m: float = _key(0.42, lo=0.01, hi=2.0, unit="m",
                                    doc="the actuated coordinate beyond this trips, where the plant has a travel "
                                        "limit (the cart's rail ends at 0.5 m)")
    angle_window_rad: float = _key(0.6, lo=0.01, hi=math.pi, unit="rad",
                                   doc="while balancing, the unactuated angle beyond this trips")
    catch_angle_rad: float = _key(0.12, lo=0.0, hi=math.pi, unit="rad",
                                  doc="start: the law engages with the unactuated angle inside this")
    catch_rate_rad_s: float = _key(1.0, lo=0.0, hi=100.0, unit="rad/s", doc="... and its rate inside this")
    catch_timeout_s: float = _key(120.0, lo=0.1, hi=1e6, unit="s", doc="not caught this long after start: trip")


@dataclass(frozen=True)
class ReferenceSection:
    kind: str = _key("setpoint", choices=("setpoint", "step", "square", "smooth"), doc="the cart reference")
    setpoint_m: float = _key(0.0, lo=-1.0, hi=1.0, unit="m", doc="the set point (and the trajectories' centre)")
    amplitude_m: float = _key(0.1, lo=0.0, hi=1.0, unit="m", doc="step / square / smooth amplitude")
    period_s: float = _key(10.0, lo=0.01, hi=1e6, unit="s", doc="square / smooth period")
    start_s: float = _key(0.0, lo=0.0, hi=1e6, unit="s", doc="when the trajectory starts, after the catch")
    rate_limit_m_s: float = _key(0.3, lo=0.001, hi=10.0, unit="m/s", doc="the reference moves at most this fast")


@dataclass(frozen=True)
class TelemetrySection:
    path: str = _key("telemetry", doc="directory of the run logs (relative to this config file); each run writes "
                                      "<path>/<stamp>-<n>/ and <path>/latest points at it")
    ring_rows: int = _key(1 << 16, lo=1024, hi=1 << 24, unit="rows", doc="rows the writer may fall behind before a trip")
    mat: bool = _key(False, doc="also write a MATLAB .mat at the end of a run")


@dataclass(frozen=True)
class DaemonSection:
    socket: str = _key("/run/rtctl/rtctl.sock", doc="the control socket (Unix domain; a lock file beside it)")
    socket_mode: int = _key(0o660, lo=0, hi=0o777, octal=True, doc="the socket's permission bits")
    driver_watchdog_ms: float = _key(20.0, lo=1.0, hi=60.0, unit="ms",
                                     doc="the driver stops the motor when no COMMAND came for this long")
    trajectory_dir: str = _key("", doc="directory `ctl trajectory` files must be in (relative to this config file); "
                                       "'' = the config file's directory")
    max_clients: int = _key(8, lo=1, hi=256, doc="control socket connections served at once; more are refused")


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
    """``value`` checked against the key's type and range; ConfigError names the key."""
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
    if cfg.loop.pacing == "lockstep" and not bench_transport(cfg.transport):
        raise ConfigError("loop.pacing = 'lockstep' is for the lockstep HIL bench only (a pty, udp_multicast, "
                          "virtual or vcan transport): a real driver needs realtime pacing")
    if 0.0 < cfg.estimator.accel_noise < MIN_ACCEL_NOISE:
        raise ConfigError(f"estimator.accel_noise = {cfg.estimator.accel_noise!r}: 0 (the controller file's own) or "
                          f"at least {MIN_ACCEL_NOISE:g} (below it the filter ignores its encoders)")
    cpus = os.cpu_count() or 1
    missing = [c for c in cfg.realtime.cpu_affinity if not 0 <= c < cpus]
    if missing:
        raise ConfigError(f"realtime.cpu_affinity: CPU {missing[0]} does not exist (this machine has CPUs 0-{cpus - 1})")
    plant = plants.get(cfg.rig.plant)
    if plant.actuated[0] in plant.state_limits:  # a travel limit: the reference must stay inside it
        if cfg.safety.cart_soft_limit_m <= cfg.reference.amplitude_m and cfg.reference.kind != "setpoint":
            raise ConfigError("reference.amplitude_m must be inside safety.cart_soft_limit_m")
        if abs(cfg.reference.setpoint_m) >= cfg.safety.cart_soft_limit_m:
            raise ConfigError("reference.setpoint_m must be inside safety.cart_soft_limit_m")
    return cfg


def bench_transport(transport: TransportSection) -> bool:
    """True for the transports only a simulated rig is on: a pseudo-terminal, python-can's
    udp_multicast or virtual bus, a vcan interface."""
    if transport.kind == "serial":
        return os.path.realpath(transport.device).startswith("/dev/pts/")
    return transport.interface in ("udp_multicast", "virtual") or (
        transport.interface == "socketcan" and transport.channel.startswith("vcan"))


# Controller names that are not files (rtctl/controller/gains.py)
CONTROLLER_NAMES = ("book", "tuned", "tuned-lqr")


def resolve_paths(cfg: RigConfig, base: Path) -> RigConfig:
    """The config with every relative path made absolute against ``base`` (the config
    file's directory): a daemon started from another directory (systemd's
    WorkingDirectory) finds the same files."""
    def under(text: str) -> str:
        if not text:
            return text
        path = Path(text).expanduser()
        return str(path) if path.is_absolute() else str((base / path).resolve())

    gains = cfg.controller.gains
    if gains not in CONTROLLER_NAMES:
        gains = under(gains)
    return replace(
        cfg,
        controller=replace(cfg.controller, gains=gains),
        telemetry=replace(cfg.telemetry, path=under(cfg.telemetry.path)),
        transport=replace(cfg.transport, can_log=under(cfg.transport.can_log)),
        daemon=replace(cfg.daemon, socket=under(cfg.daemon.socket),
                       trajectory_dir=under(cfg.daemon.trajectory_dir) or str(base.resolve())),
    )


def load_config(path: str | Path) -> RigConfig:
    """Read and validate a rig configuration file; relative paths in it are taken
    relative to the file's own directory."""
    p = Path(path)
    if p.is_dir():
        raise ConfigError(f"config {str(p)!r} is a directory: give the rig's .toml file")
    if not p.exists():
        raise ConfigError(f"config file {str(p)!r} not found")
    try:
        text = p.read_bytes().decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ConfigError(f"{p}: not UTF-8 text (byte {exc.start}): a TOML file must be UTF-8") from None
    except OSError as exc:
        raise ConfigError(f"{p}: cannot read: {exc.strerror}") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{p}: not valid TOML: {exc}") from None
    return resolve_paths(config_from_mapping(data), p.parent)


def _shown(value: Any, meta: dict) -> str:
    if meta.get("octal"):
        return f"0o{value:o}"
    if isinstance(value, tuple):
        return repr(list(value))
    if isinstance(value, bool):
        return "true" if value else "false"
    return repr(value).replace("'", '"')


def describe_defaults() -> str:
    """Every key with its default, range, unit and one-line description: for
    ``rtctl daemon --help-config`` and the docs."""
    lines = []
    for f in fields(RigConfig):
        lines.append(f"[{f.name}]")
        for g in fields(type(f.default)):
            meta = dict(g.metadata)
            fmt = (lambda v: f"0o{v:o}") if meta.get("octal") else (lambda v: f"{v:g}" if isinstance(v, float) else str(v))
            allowed = (f"one of {', '.join(map(str, meta['choices']))}" if meta.get("choices") else
                       f"{fmt(meta['lo'])} .. {fmt(meta['hi'])}" if meta.get("lo") is not None else "")
            unit = f" [{meta['unit']}]" if meta.get("unit") else ""
            text = f"  {g.name} = {_shown(getattr(f.default, g.name), meta)}{unit}"
            lines.append(f"{text:<46} {allowed:<28} {meta.get('doc', '')}".rstrip())
    return "\n".join(lines)
