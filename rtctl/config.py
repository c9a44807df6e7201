"""The rig configuration (TOML), validated at load with errors that name the key.

Every key has a default that suits the book's cart-pole rig; a file only says
what differs. Unknown keys are errors (a typo must not silently fall back to a
default). Example files: ``examples/rig-cartpole.toml``, ``examples/rig-crane.toml``.
"""

from __future__ import annotations

import math
import os
import tomllib
from dataclasses import fields, replace
from pathlib import Path
from typing import Annotated, Any, Iterator, Literal, get_args, get_origin

from pydantic import Field, Strict, ValidationError
from pydantic.dataclasses import dataclass
from pydantic.fields import FieldInfo

import plants
from firmware_protocol.driver_rules import MOTOR_FORCE_LIMIT_N
from firmware_protocol.encoder_scales import DEFAULT_CART_COUNTS_PER_METRE, DEFAULT_PEND_COUNTS_PER_REV

# The plants a rig of two encoders and one motor can run (the wire's SENSOR has two counts,
# COMMAND one input): rtctl.runtime.rig_model maps their coordinates onto the channels.
RUNTIME_PLANTS: tuple[str, ...] = tuple(
    name for name in plants.NAMES if plants.get(name).n == 2 and len(plants.get(name).input_names) == 1)


class ConfigError(ValueError):
    """A configuration value that is missing, mistyped or out of range; names the key."""


# pydantic validates every key. Strict: TOML has real types, so "3" is not a number and
# true is not 1 (an int key still takes no float, a float key takes an int). Unknown keys
# are errors (a typo must not silently fall back to a default); inf/nan are refused.
_TOML = {"strict": True, "extra": "forbid", "allow_inf_nan": False}


def _key(default: Any = None, *, lo: float | None = None, hi: float | None = None, doc: str = "", unit: str = "",
         octal: bool = False, lax_list: bool = False) -> Any:
    """A config key: its default, range, one-line description and unit (choices are the
    annotation's Literal). ``lax_list``: a TOML array for a tuple key (strict wants a tuple)."""
    return Field(default, ge=lo, le=hi, description=doc, strict=False if lax_list else None,
                 json_schema_extra={"unit": unit, "octal": octal})


@dataclass(frozen=True, config=_TOML)
class RigSection:
    plant: Literal[RUNTIME_PLANTS] = _key("cartpole", doc="the plant the rig runs (plants/): two coordinates, one input")
    node_id: int = _key(0, lo=0, hi=63, doc="the motor driver's node id on the bus")


@dataclass(frozen=True, config=_TOML)
class TransportSection:
    kind: Literal["can", "serial"] = _key("can", doc="CAN (python-can) or serial (pyserial)")
    interface: Literal["udp_multicast", "socketcan", "virtual", "serial", "slcan", "pcan", "kvaser", "vector"] = _key(
        "udp_multicast", doc="python-can interface; udp_multicast only inside a private network namespace")
    channel: str = _key("239.74.163.2", doc="python-can channel: can0 / vcan0 for socketcan, the multicast group")
    port: int = _key(43113, lo=1, hi=65535, doc="udp_multicast port")
    bitrate: int = _key(1_000_000, lo=10_000, hi=8_000_000, unit="bit/s", doc="CAN bit rate (1 Mbit/s at 2 kHz)")
    device: str = _key("/dev/ttyUSB0", doc="serial device (a USB-serial adapter, or the HIL rig's pty)")
    baudrate: int = _key(1_000_000, lo=9600, hi=12_000_000, unit="baud", doc="serial speed (460800 at least at 1 kHz)")
    can_log: str = _key("", doc="python-can Logger file of every frame (.asc, .blf, .log = candump); '' = off")


@dataclass(frozen=True, config=_TOML)
class LoopSection:
    rate_hz: float = _key(1000.0, lo=10.0, hi=5000.0, unit="Hz", doc="control rate")
    pacing: Literal["realtime", "lockstep"] = _key(
        "realtime", doc="realtime: a cycle per deadline; lockstep: cycles back to back, for a lockstep HIL bench "
                        "only (its rig time advances one period per SYNC)")
    sensor_timeout_fraction: float = _key(0.8, lo=0.05, hi=0.95, unit="periods",
                                          doc="how long after SYNC the loop waits for the SENSOR it needs")
    lockstep_timeout_s: float = _key(0.5, lo=0.001, hi=10.0, unit="s",
                                     doc="lockstep pacing: the SENSOR wait (longer than any stall of the machine)")
    overrun_policy: Literal["skip", "late"] = _key(
        "skip", doc="a cycle that ended after the next deadline: skip the missed deadlines, or run late")
    overrun_bucket_capacity: float = _key(50.0, lo=1.0, hi=1e6, unit="overruns",
                                          doc="leaky bucket of overruns: full = the loop cannot hold its rate (trip)")
    overrun_bucket_leak: float = _key(0.05, lo=0.0, hi=1.0, unit="per cycle", doc="what leaks out of the bucket")
    wake: Literal["sleep", "spin"] = _key(
        "sleep", doc="sleep: clock_nanosleep to the deadline; spin: sleep until spin_us before it, then spin")
    spin_us: float = _key(200.0, lo=0.0, hi=5000.0, unit="us", doc="wake = spin: how long before the deadline to spin")
    rehearse: bool = _key(True, doc="wake = spin: run the cycle's compiled call on scratch copies while spinning, "
                                    "so it is cache-warm when the SENSOR comes")
    max_missed_sensors: int = _key(10, lo=1, hi=1000, unit="cycles",
                                   doc="cycles in a row without a new SENSOR before the loop trips")
    sensor_delay_cycles: int = _key(0, lo=0, hi=20, unit="cycles",
                                    doc="how old a SENSOR the loop waits for: 0 = SENSOR(k) in cycle k; 1 = SENSOR(k-1) "
                                        "(reply latency about a period), predicted to now by the estimator")


@dataclass(frozen=True, config=_TOML)
class RealtimeSection:
    sched_fifo_priority: int = _key(0, lo=0, hi=99, doc="SCHED_FIFO priority of the loop thread; 0 = leave the scheduler")
    cpu_affinity: tuple[Annotated[int, Strict()], ...] = _key(
        (), lax_list=True, doc="CPUs of the loop thread, e.g. [1]; [] = leave it")
    mlockall: bool = _key(False, doc="lock the process's memory (no page fault in a cycle)")
    timer_slack_ns: int = _key(0, lo=0, hi=1_000_000, unit="ns", doc="the loop thread's timer slack; 0 = leave it")
    gc: Literal["on", "freeze", "disable"] = _key("freeze", doc="the garbage collector while the loop runs")
    cpu_dma_latency_us: int = _key(-1, lo=-1, hi=100_000, unit="us",
                                   doc="PM QoS: forbid idle states slower to leave than this (0 = stay awake); -1 = leave it")


@dataclass(frozen=True, config=_TOML)
class ControllerSection:
    gains: str = _key("tuned", doc="book | tuned | tuned-lqr | path of a controller file from rtctl tune "
                                   "(relative to this config file)")
    force_limit_n: float = _key(0.0, lo=0.0, hi=MOTOR_FORCE_LIMIT_N, unit="N or N m",
                                doc="the input clamp (the law's and the driver's SET_LIMITS); 0 = the plant's "
                                    "own (the book's rig: 6 N), else the motor's")
    deadband_n: float = _key(0.0, lo=0.0, hi=MOTOR_FORCE_LIMIT_N, unit="N or N m",
                             doc="the motor's dead zone (a command F gives sign(F) max(|F| - d, 0)): each COMMAND "
                                 "steps over it, F + sign(F) d; 0 = none. Measure it: the smallest command that "
                                 "moves the cart. The estimator still models the law's F")
    deadband_ramp_n: float = _key(0.0, lo=0.0, hi=MOTOR_FORCE_LIMIT_N, unit="N or N m",
                                  doc="the step over the dead zone ramps in over |F| < this (the law's force "
                                      "crossing zero at rest is not a +-d step each time); 0 = half the dead zone")


@dataclass(frozen=True, config=_TOML)
class EncoderSection:
    cart_counts_per_m: float = _key(DEFAULT_CART_COUNTS_PER_METRE, lo=100.0, hi=1e7, unit="counts/m",
                                    doc="cart encoder scale")
    pend_counts_per_rev: int = _key(DEFAULT_PEND_COUNTS_PER_REV, lo=64, hi=1 << 20, unit="counts/rev",
                                    doc="pendulum encoder scale")
    pend_offset_counts: int = _key(0, doc="pendulum counts at the plant's theta = 0 (0: the driver zeroes there)")
    cart_sign: Literal[1, -1] = _key(1, doc="-1 if the cart encoder counts against positive force")
    pend_sign: Literal[1, -1] = _key(1, doc="-1 if the pendulum encoder counts clockwise")


DEFAULT_ACCEL_NOISE = 0.03  # the Kalman filter's, for a controller file that names none (the book's gains)
MIN_ACCEL_NOISE = 1e-4      # the smallest a configuration may set


@dataclass(frozen=True, config=_TOML)
class EstimatorSection:
    kind: Literal["kalman", "difference"] = _key("kalman", doc="what the law sees: the Kalman filter, or "
                                                                     "filtered differences of the counts")
    accel_noise: float = _key(0.0, lo=0.0, hi=1e4, unit="units/s^2",
                              doc="Kalman process noise: larger trusts the encoders more; 0: the controller "
                                  "file's own [estimator] (what its certificate was computed with), else "
                                  f"{DEFAULT_ACCEL_NOISE:g}")
    difference_filter_ms: float = _key(10.0, lo=0.0, hi=1000.0, unit="ms", doc="kind = difference: the velocity filter")


def controller_accel_noise(controller_accel: float | None) -> float:
    """The controller file's acceleration noise (what its certificate was computed with),
    else the default: what the loop and ``rtctl sim --digital`` run without an override."""
    return float(controller_accel) if controller_accel else DEFAULT_ACCEL_NOISE


def accel_noise_for(cfg: "RigConfig", controller_accel: float | None) -> float:
    """The acceleration noise the loop's Kalman filter runs with: the configuration's when
    it names one, else :func:`controller_accel_noise`."""
    if cfg.estimator.accel_noise > 0.0:
        return float(cfg.estimator.accel_noise)
    return controller_accel_noise(controller_accel)


@dataclass(frozen=True, config=_TOML)
class SafetySection:
    travel_soft_limit: float = _key(0.42, lo=0.01, hi=2.0, unit="m",
                                    doc="the actuated coordinate beyond this trips, where the plant declares a "
                                        "travel limit (the cart's rail ends at 0.5 m)")
    angle_window_rad: float = _key(0.6, lo=0.01, hi=math.pi, unit="rad",
                                   doc="while balancing, the unactuated angle beyond this trips")
    catch_angle_rad: float = _key(0.12, lo=0.0, hi=math.pi, unit="rad",
                                  doc="start: the law engages with the unactuated angle inside this")
    catch_rate_rad_s: float = _key(1.0, lo=0.0, hi=100.0, unit="rad/s", doc="... and its rate inside this")
    catch_timeout_s: float = _key(120.0, lo=0.1, hi=1e6, unit="s", doc="not caught this long after start: trip")


@dataclass(frozen=True, config=_TOML)
class SwingupSection:
    gains: str = _key("", doc="'' = no swing-up; tuned = the shipped swing-up of the plant (rtctl/tuned/"
                              "<plant>-swingup.toml); else the path of a file from rtctl tune --swingup "
                              "(relative to this config file)")
    method: Literal["auto", "plan", "energy"] = _key(
        "auto", doc="auto = track the file's minimum-time plan if it fits this rig (rate, clamp, travel), "
                    "else the energy law; plan = the plan or a config error; energy = the energy law (a "
                    "failed catch always swings again on it)")
    budget_s: float = _key(15.0, lo=1.0, hi=600.0, unit="s",
                           doc="swingup: not caught (and held) this long after the command: trip")
    retries: int = _key(3, lo=0, hi=20, doc="catches that fail (the angle leaves twice the handover window) "
                                             "and swing again before the next failure trips")
    hanging_window_rad: float = _key(0.3, lo=0.01, hi=math.pi, unit="rad",
                                     doc="swingup is allowed with the pendulum this close to hanging ...")
    hanging_rate_rad_s: float = _key(1.0, lo=0.01, hi=100.0, unit="rad/s", doc="... and swinging slower than this")
    rate_limit_rad_s: float = _key(0.0, lo=0.0, hi=1000.0, unit="rad/s",
                                   doc="while swinging, the pendulum faster than this trips; 0 = 1.5 x the "
                                       "rate the swing's target energy gives at the bottom")


@dataclass(frozen=True, config=_TOML)
class ReferenceSection:
    kind: Literal["setpoint", "step", "square", "smooth"] = _key(
        "setpoint", doc="the reference of the actuated coordinate (the cart; the Furuta arm), in its unit")
    setpoint: float = _key(0.0, lo=-10.0, hi=10.0, unit="m | rad", doc="the set point (and the trajectories' centre)")
    amplitude: float = _key(0.1, lo=0.0, hi=10.0, unit="m | rad", doc="step / square / smooth amplitude")
    period_s: float = _key(10.0, lo=0.01, hi=1e6, unit="s", doc="square / smooth period")
    start_s: float = _key(0.0, lo=0.0, hi=1e6, unit="s", doc="when the trajectory starts, after the catch")
    rate_limit: float = _key(0.3, lo=0.001, hi=10.0, unit="m/s | rad/s", doc="the reference moves at most this fast")


MIN_ROTATE_S = 60.0  # a segment a minute at most: a week is 10,080 of them


@dataclass(frozen=True, config=_TOML)
class TelemetrySection:
    path: str = _key("telemetry", doc="directory of the run logs (relative to this config file); each run writes "
                                      "<path>/<stamp>-<n>/ and <path>/latest points at it")
    ring_rows: int = _key(1 << 16, lo=1024, hi=1 << 24, unit="rows", doc="rows the writer may fall behind before a trip")
    mat: bool = _key(False, doc="also write a MATLAB .mat of each segment")
    rotate_mb: int = _key(256, lo=1, hi=4000, unit="MB",
                          doc="a new segment (its own .f64, .json, .npz) once the open one holds this many "
                              "10^6 bytes of rows: 16 min at 1 kHz (docs/telemetry.md)")
    rotate_s: float = _key(0.0, lo=0.0, hi=604800.0, unit="s",
                           doc=f"also a new segment once the open one is this old; 0 = off, else at least "
                               f"{MIN_ROTATE_S:g}")

    @property
    def rotate_bytes(self) -> int:
        """``rotate_mb`` in bytes, as TelemetryWriter takes it."""
        return self.rotate_mb * 1_000_000


@dataclass(frozen=True, config=_TOML)
class DaemonSection:
    socket: str = _key("/run/rtctl/rtctl.sock", doc="the control socket (Unix domain; a lock file beside it)")
    socket_mode: int = _key(0o660, lo=0, hi=0o777, octal=True, doc="the socket's permission bits")
    driver_watchdog_ms: float = _key(20.0, lo=1.0, hi=60.0, unit="ms",
                                     doc="the driver stops the motor when no COMMAND came for this long")
    trajectory_dir: str = _key("", doc="directory `ctl trajectory` files must be in (relative to this config file); "
                                       "'' = the config file's directory")
    max_clients: int = _key(8, lo=1, hi=256, doc="control socket connections served at once; more are refused")


@dataclass(frozen=True, config=_TOML)
class LiveSection:
    enabled: bool = _key(False, doc="serve the live view while the daemon runs (rtctl scope as a child process: "
                                    "a web page and a Foxglove WebSocket on localhost; docs/live-view.md)")
    host: str = _key("127.0.0.1", doc="address the live view serves on (127.0.0.1: this PC only)")
    http_port: int = _key(8080, lo=0, hi=65535, doc="the scope page's port (0: any free one)")
    foxglove_port: int = _key(8765, lo=-1, hi=65535, doc="the Foxglove WebSocket's port (0: any free one; -1: none)")
    rate_hz: float = _key(100.0, lo=1.0, hi=1000.0, unit="Hz", doc="samples per second sent to the screens")
    max_clients: int = _key(4, lo=1, hi=64, doc="live clients served at once; more are refused")


@dataclass(frozen=True, config=_TOML)
class RigConfig:
    rig: RigSection = RigSection()
    transport: TransportSection = TransportSection()
    loop: LoopSection = LoopSection()
    realtime: RealtimeSection = RealtimeSection()
    controller: ControllerSection = ControllerSection()
    encoders: EncoderSection = EncoderSection()
    estimator: EstimatorSection = EstimatorSection()
    safety: SafetySection = SafetySection()
    swingup: SwingupSection = SwingupSection()
    reference: ReferenceSection = ReferenceSection()
    telemetry: TelemetrySection = TelemetrySection()
    daemon: DaemonSection = DaemonSection()
    live: LiveSection = LiveSection()

    @property
    def dt(self) -> float:
        return 1.0 / self.loop.rate_hz


# Keys that were named after the cart while the runtime ran only the cart-pole: a file that
# still uses one is told the new name (its value means the same: the actuated coordinate's).
RENAMED_KEYS: dict[tuple[str, str], str] = {
    ("safety", "cart_soft_limit_m"): "travel_soft_limit",
    ("reference", "setpoint_m"): "setpoint",
    ("reference", "amplitude_m"): "amplitude",
    ("reference", "rate_limit_m_s"): "rate_limit",
}


def _section(cls: type, name: str, table: Any) -> Any:
    """One [section] from its TOML table; ConfigError names the key."""
    if not isinstance(table, dict):
        raise ConfigError(f"[{name}] must be a table")
    for key in table:
        if (name, key) in RENAMED_KEYS:
            raise ConfigError(f"{name}.{key} is now {name}.{RENAMED_KEYS[name, key]} (the same value: the actuated "
                              f"coordinate's, in its unit)")
    try:
        return cls(**table)
    except ValidationError as exc:
        raise ConfigError(_explain(exc.errors(include_url=False)[0], cls, name)) from None


_EXPECTED = {"int_type": "an integer", "float_type": "a number", "bool_type": "true or false",
             "string_type": "a string", "tuple_type": "a list of integers", "list_type": "a list"}


def _explain(error: dict, cls: type, name: str) -> str:
    """pydantic's first complaint about a section, as one line in this file's words."""
    head, *rest = error["loc"]
    key = f"{name}.{head}" + "".join(f"[{part}]" for part in rest)
    kind, got = error["type"], error.get("input")
    info = cls.__pydantic_fields__.get(head)
    if kind == "unexpected_keyword_argument":
        return f"unknown key {name}.{head} (known: {', '.join(cls.__pydantic_fields__)})"
    if kind == "literal_error":
        return f"{key} must be one of {', '.join(map(repr, choices_of(info)))}, got {got!r}"
    if kind in ("greater_than_equal", "less_than_equal", "greater_than", "less_than"):
        lo, hi = bounds_of(info)
        return f"{key} = {got!r} is out of range [{lo}, {hi}]"
    if kind == "finite_number":
        return f"{key} must be finite"
    if kind in _EXPECTED:
        return f"{key} must be {_EXPECTED[kind]}, got {got!r}"
    return f"{key}: {error['msg']}, got {got!r}"


def choices_of(info: FieldInfo | None) -> tuple:
    """The values a Literal key allows (empty for any other key)."""
    if info is None or get_origin(info.annotation) is not Literal:
        return ()
    return get_args(info.annotation)


def bounds_of(info: FieldInfo | None) -> tuple[float | None, float | None]:
    """A key's [lo, hi] range (None where open)."""
    lo = hi = None
    for rule in () if info is None else info.metadata:
        lo = getattr(rule, "ge", lo)
        hi = getattr(rule, "le", hi)
    return lo, hi


def config_keys() -> Iterator[tuple[str, str, Any, FieldInfo]]:
    """Every key: (section, key, default, pydantic's FieldInfo), in file order."""
    for section in fields(RigConfig):
        cls = type(section.default)
        for key, info in cls.__pydantic_fields__.items():
            yield section.name, key, getattr(section.default, key), info


def config_from_mapping(data: dict[str, Any]) -> RigConfig:
    """Validate a parsed TOML document into a :class:`RigConfig`."""
    sections = {f.name: f for f in fields(RigConfig)}
    unknown = sorted(set(data) - set(sections))
    if unknown:
        raise ConfigError(f"unknown section [{unknown[0]}] (known: {', '.join(sections)})")
    built = {name: _section(type(f.default), name, data.get(name, {})) for name, f in sections.items()}
    cfg = RigConfig(**built)
    if cfg.loop.pacing == "lockstep" and not bench_transport(cfg.transport):
        raise ConfigError("loop.pacing = 'lockstep' is for the lockstep HIL bench only (a pty, udp_multicast, "
                          "virtual or vcan transport): a real driver needs realtime pacing")
    if 0.0 < cfg.estimator.accel_noise < MIN_ACCEL_NOISE:
        raise ConfigError(f"estimator.accel_noise = {cfg.estimator.accel_noise!r}: 0 (the controller file's own) or "
                          f"at least {MIN_ACCEL_NOISE:g} (below it the filter ignores its encoders)")
    if 0.0 < cfg.telemetry.rotate_s < MIN_ROTATE_S:
        raise ConfigError(f"telemetry.rotate_s = {cfg.telemetry.rotate_s!r}: 0 (off) or at least {MIN_ROTATE_S:g} s")
    cpus = os.cpu_count() or 1
    missing = [c for c in cfg.realtime.cpu_affinity if not 0 <= c < cpus]
    if missing:
        raise ConfigError(f"realtime.cpu_affinity: CPU {missing[0]} does not exist (this machine has CPUs 0-{cpus - 1})")
    plant = plants.get(cfg.rig.plant)
    if cfg.swingup.gains and plant.pendulum is None:
        raise ConfigError(f"swingup.gains: {plant.name} declares no swinging pendulum (a swing-up needs one); "
                          f"leave it '' for this rig")
    if plant.actuated[0] in plant.state_limits:  # a travel limit: the reference must stay inside it
        if cfg.safety.travel_soft_limit <= cfg.reference.amplitude and cfg.reference.kind != "setpoint":
            raise ConfigError("reference.amplitude must be inside safety.travel_soft_limit")
        if abs(cfg.reference.setpoint) >= cfg.safety.travel_soft_limit:
            raise ConfigError("reference.setpoint must be inside safety.travel_soft_limit")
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
    swing = cfg.swingup.gains
    if swing != "tuned":
        swing = under(swing)
    return replace(
        cfg,
        controller=replace(cfg.controller, gains=gains),
        swingup=replace(cfg.swingup, gains=swing),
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


def _shown(value: Any, octal: bool) -> str:
    if octal:
        return f"0o{value:o}"
    if isinstance(value, tuple):
        return repr(list(value))
    if isinstance(value, bool):
        return "true" if value else "false"
    return repr(value).replace("'", '"')


def describe_defaults() -> str:
    """Every key with its default, range, unit and one-line description: for
    ``rtctl daemon --help-config`` and the docs."""
    lines: list[str] = []
    current = ""
    for section, key, default, info in config_keys():
        if section != current:
            current = section
            lines.append(f"[{section}]")
        extra = info.json_schema_extra or {}
        octal = bool(extra.get("octal"))
        fmt = (lambda v: f"0o{v:o}") if octal else (lambda v: f"{v:g}" if isinstance(v, float) else str(v))
        lo, hi = bounds_of(info)
        choices = choices_of(info)
        allowed = (f"one of {', '.join(map(str, choices))}" if choices else
                   f"{fmt(lo)} .. {fmt(hi)}" if lo is not None else "")
        unit = f" [{extra['unit']}]" if extra.get("unit") else ""
        text = f"  {key} = {_shown(default, octal)}{unit}"
        lines.append(f"{text:<46} {allowed:<28} {info.description or ''}".rstrip())
    return "\n".join(lines)
