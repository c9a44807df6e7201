"""The HIL rig's configuration (TOML), validated at load with errors that name the key.

Every key has a default that suits the book's cart-pole rig, so a file only
says what differs; unknown keys are errors (a typo must never silently fall
back to a default). The sections and their keys are documented in docs/hil.md
and by ``python -m hil --help-config``; example files are in hil/examples/.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Any, Mapping

from firmware_protocol import FaultFlags
from firmware_protocol.driver_rules import BOOT_LIMITS_CONFIG, MOTOR_FORCE_LIMIT_N
from firmware_protocol.encoder_scales import DEFAULT_CART_COUNTS_PER_METRE, DEFAULT_PEND_COUNTS_PER_REV


class ConfigError(ValueError):
    """A configuration value that is unknown, mistyped or out of range; the message names the key."""


def _spec(lo: float | None = None, hi: float | None = None, choices: tuple | None = None, doc: str = "") -> dict:
    return {"lo": lo, "hi": hi, "choices": choices, "doc": doc}


# Faults the scenario may raise in the driver at a given time (the rest are the
# firmware's own: WATCHDOG, ESTOP_COMMAND, CART_LIMIT, VERSION_MISMATCH).
INJECTABLE_FAULTS: tuple[str, ...] = (
    "OVERCURRENT", "ENCODER", "UNDERVOLTAGE", "OVERTEMPERATURE", "ESTOP_INPUT", "CAN_BUS",
)


@dataclass(frozen=True)
class RigSection:
    plant: str = field(default="cartpole", metadata=_spec(doc="plants name with one input and two coordinates"))
    node_id: int = field(default=0, metadata=_spec(0, 63, doc="driver node id on the bus"))
    internal_hz: float = field(default=10_000.0, metadata=_spec(10_000.0, 200_000.0, doc="fixed RK4 rate"))
    pace_chunk_ms: float = field(default=1.0, metadata=_spec(0.1, 50.0,
                                 doc="longest stretch of plant time integrated in one go without bus traffic"))
    initial: Mapping[str, float] = field(default_factory=dict, metadata=_spec(doc="initial state by state name"))
    params: Mapping[str, float] = field(default_factory=dict, metadata=_spec(doc="plant parameter overrides"))
    hold: str = field(default="none", metadata=_spec(
        choices=("none", "until_driven", "until_enabled"),
        doc="a hand holds the plant at `initial` until the controller first drives the motor (a COMMAND with "
            "a force), or until the driver is first ENABLED; SIGUSR1 to the rig releases it at once"))
    clock: str = field(default="wall", metadata=_spec(
        choices=("wall", "lockstep"),
        doc="wall: rig time follows the wall clock; lockstep: it advances one control period per SYNC"))
    lockstep_rate_hz: float = field(default=1000.0, metadata=_spec(10.0, 10_000.0,
                                    doc="clock = lockstep: the host's control rate (one period per SYNC)"))
    scenario_clock: str = field(default="rig", metadata=_spec(
        choices=("rig", "release"), doc="scenario times (at_s) count from the rig's start, or from the hand's release"))


@dataclass(frozen=True)
class DriverSection:
    hard_limit_n: float = field(default=MOTOR_FORCE_LIMIT_N, metadata=_spec(0.1, MOTOR_FORCE_LIMIT_N,
                                doc="what the motor can give at most, whatever is commanded"))
    force_limit_n: float = field(default=BOOT_LIMITS_CONFIG.force_limit, metadata=_spec(0.0, MOTOR_FORCE_LIMIT_N,
                                 doc="boot value of the SET_LIMITS clamp (reported in LIMITS_CONFIG)"))
    lag_ms: float = field(default=1.0, metadata=_spec(0.0, 1000.0, doc="first-order lag time constant, 0 = none"))
    deadband_n: float = field(default=0.0, metadata=_spec(0.0, 5.0, doc="dead zone: |F| below it gives 0, above it F - sign(F) d"))
    brake_damping_n_s_per_m: float = field(default=30.0, metadata=_spec(0.0, 1000.0,
                                           doc="BRAKE stop action: force -c v of the shorted windings"))
    supply_voltage_v: float = field(default=24.0, metadata=_spec(1.0, 600.0, doc="DC bus voltage at no load"))
    supply_resistance_ohm: float = field(default=0.1, metadata=_spec(0.0, 100.0, doc="supply sag per ampere"))
    force_constant_n_per_a: float = field(default=7.85, metadata=_spec(0.01, 1000.0,
                                          doc="force per motor ampere (Kt / pulley radius)"))
    undervoltage_v: float = field(default=18.0, metadata=_spec(0.0, 600.0,
                                  doc="bus voltage reported while an injected UNDERVOLTAGE lasts"))
    firmware_version: tuple[int, ...] = field(default=(1, 0, 0), metadata=_spec(0, 255, doc="major, minor, patch"))


@dataclass(frozen=True)
class EncoderSection:
    cart_counts_per_m: float = field(default=DEFAULT_CART_COUNTS_PER_METRE, metadata=_spec(100.0, 1e7,
                                     doc="linear coordinate counts per metre"))
    pend_counts_per_rev: int = field(default=DEFAULT_PEND_COUNTS_PER_REV, metadata=_spec(64, 1 << 20,
                                     doc="angular coordinate counts per revolution"))
    cart_offset_counts: int = field(default=0, metadata=_spec(-(1 << 30), 1 << 30, doc="counts at the plant's zero"))
    pend_offset_counts: int = field(default=0, metadata=_spec(-(1 << 30), 1 << 30,
                                    doc="counts at the plant's zero (1024: a rig zeroed hanging, cart-pole)"))


@dataclass(frozen=True)
class TransportSection:
    kind: str = field(default="can", metadata=_spec(choices=("can", "serial")))
    interface: str = field(default="udp_multicast", metadata=_spec(choices=("udp_multicast", "socketcan", "virtual")))
    channel: str = field(default="239.74.163.2", metadata=_spec(doc="multicast group, or socketcan interface"))
    port: int = field(default=43113, metadata=_spec(1, 65535, doc="udp_multicast port"))
    netns: bool = field(default=False, metadata=_spec(doc="udp_multicast: unshare a private network namespace first"))
    serial_link: str = field(default="", metadata=_spec(doc="serial: also make this symlink to the pty slave"))


@dataclass(frozen=True)
class DriverFaultEvent:
    at_s: float = field(default=0.0, metadata=_spec(0.0, 1e7))
    fault: str = field(default="OVERCURRENT", metadata=_spec(choices=INJECTABLE_FAULTS))
    duration_s: float = field(default=0.0, metadata=_spec(0.0, 1e7, doc="how long the cause persists"))

    @property
    def flag(self) -> FaultFlags:
        return FaultFlags[self.fault]


@dataclass(frozen=True)
class FaultSection:
    seed: int = field(default=1, metadata=_spec(0, 2**63 - 1))
    latency_fixed_us: float = field(default=0.0, metadata=_spec(0.0, 1e6, doc="added to every reply"))
    latency_jitter: str = field(default="none", metadata=_spec(choices=("none", "uniform", "normal")))
    latency_jitter_us: float = field(default=0.0, metadata=_spec(0.0, 1e6,
                                     doc="uniform: width of [0, w); normal: sigma (negative draws clip to 0)"))
    tx_loss_rate: float = field(default=0.0, metadata=_spec(0.0, 1.0, doc="rig -> host frames dropped"))
    rx_loss_rate: float = field(default=0.0, metadata=_spec(0.0, 1.0, doc="host -> rig frames dropped"))
    duplicate_rate: float = field(default=0.0, metadata=_spec(0.0, 1.0, doc="rig -> host frames sent twice"))
    reorder_rate: float = field(default=0.0, metadata=_spec(0.0, 1.0, doc="rig -> host frames held back behind the next"))
    corrupt_rate: float = field(default=0.0, metadata=_spec(0.0, 1.0, doc="serial only: frames with one byte flipped"))
    glitch_rate: float = field(default=0.0, metadata=_spec(0.0, 1.0, doc="per SENSOR: chance an encoder glitch burst starts"))
    glitch_samples: int = field(default=3, metadata=_spec(1, 10_000, doc="SENSORs per burst"))
    glitch_counts: int = field(default=50, metadata=_spec(1, 32767, doc="largest wrong-count offset in a burst"))
    glitch_channel: str = field(default="pend", metadata=_spec(choices=("pend", "cart", "both")))
    driver_fault: tuple[DriverFaultEvent, ...] = field(default=(), metadata=_spec(doc="array of tables"))


@dataclass(frozen=True)
class ScenarioEvent:
    at_s: float = field(default=0.0, metadata=_spec(0.0, 1e7))
    kind: str = field(default="impulse", metadata=_spec(choices=("impulse", "push", "param")))
    coordinate: str = field(default="", metadata=_spec(doc="impulse: coordinate name, default the unactuated one"))
    delta_rate: float = field(default=0.0, metadata=_spec(-1e3, 1e3, doc="impulse: added to the coordinate's rate"))
    force_n: float = field(default=0.0, metadata=_spec(-1e3, 1e3, doc="push: external force on the actuated coordinate"))
    duration_s: float = field(default=0.0, metadata=_spec(0.0, 1e7, doc="push: how long"))
    name: str = field(default="", metadata=_spec(doc="param: parameter name"))
    value: float = field(default=0.0, metadata=_spec(doc="param: new value"))


@dataclass(frozen=True)
class OutputSection:
    truth: str = field(default="", metadata=_spec(doc="ground-truth .npz path, '' = none"))
    record_steps: bool = field(default=False, metadata=_spec(doc="also record every internal step"))
    summary: str = field(default="", metadata=_spec(doc="summary JSON path, '' = none"))


@dataclass(frozen=True)
class HilConfig:
    rig: RigSection = field(default_factory=RigSection)
    driver: DriverSection = field(default_factory=DriverSection)
    encoders: EncoderSection = field(default_factory=EncoderSection)
    transport: TransportSection = field(default_factory=TransportSection)
    faults: FaultSection = field(default_factory=FaultSection)
    scenario: tuple[ScenarioEvent, ...] = ()
    output: OutputSection = field(default_factory=OutputSection)


_SECTIONS = {"rig": RigSection, "driver": DriverSection, "encoders": EncoderSection,
             "transport": TransportSection, "faults": FaultSection, "output": OutputSection}


def _check_number(key: str, value: Any, spec: dict, integer: bool) -> float | int:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or (integer and not isinstance(value, int)):
        raise ConfigError(f"{key}: expected {'an integer' if integer else 'a number'}, got {value!r}")
    if not math.isfinite(value):
        raise ConfigError(f"{key}: must be finite, got {value!r}")
    lo, hi = spec.get("lo"), spec.get("hi")
    if (lo is not None and value < lo) or (hi is not None and value > hi):
        raise ConfigError(f"{key}: {value!r} outside the allowed range [{lo}, {hi}]")
    return value if integer else float(value)


def _check_value(key: str, value: Any, default: Any, spec: dict) -> Any:
    choices = spec.get("choices")
    if isinstance(default, bool):
        if not isinstance(value, bool):
            raise ConfigError(f"{key}: expected true or false, got {value!r}")
        return value
    if isinstance(default, str):
        if not isinstance(value, str):
            raise ConfigError(f"{key}: expected a string, got {value!r}")
        if choices and value not in choices:
            raise ConfigError(f"{key}: {value!r} is not one of {', '.join(choices)}")
        return value
    if isinstance(default, (int, float)):
        return _check_number(key, value, spec, integer=isinstance(default, int))
    if isinstance(default, tuple):  # tuple of ints (firmware_version)
        if not isinstance(value, list) or len(value) != len(default):
            raise ConfigError(f"{key}: expected a list of {len(default)} integers, got {value!r}")
        return tuple(_check_number(f"{key}[{i}]", v, spec, integer=True) for i, v in enumerate(value))
    if isinstance(default, Mapping):
        if not isinstance(value, Mapping):
            raise ConfigError(f"{key}: expected a table of numbers, got {value!r}")
        return {str(k): _check_number(f"{key}.{k}", v, {}, integer=False) for k, v in value.items()}
    raise TypeError(f"no validator for {key}")  # a programming error, not a config error


def _build(cls: type, table: Any, where: str) -> Any:
    if not isinstance(table, Mapping):
        raise ConfigError(f"{where}: expected a table, got {table!r}")
    known = {f.name: f for f in fields(cls)}
    unknown = sorted(set(table) - set(known))
    if unknown:
        raise ConfigError(f"{where}: unknown key(s) {', '.join(unknown)}; known: {', '.join(known)}")
    instance = cls()
    values = {}
    for name, value in table.items():
        key = f"{where}.{name}"
        if cls is FaultSection and name == "driver_fault":
            values[name] = tuple(_build(DriverFaultEvent, item, f"{key}[{i}]") for i, item in enumerate(_array(key, value)))
            continue
        values[name] = _check_value(key, value, getattr(instance, name), known[name].metadata)
    return replace(instance, **values)


def _array(key: str, value: Any) -> list:
    if not isinstance(value, list):
        raise ConfigError(f"{key}: expected an array of tables ([[{key}]])")
    return value


def check_config(config: HilConfig) -> None:
    """Rules that involve more than one key or the plant."""
    import plants

    if config.rig.plant not in plants.NAMES:
        raise ConfigError(f"rig.plant: {config.rig.plant!r} is not one of {', '.join(plants.NAMES)}")
    plant = plants.get(config.rig.plant)
    if plant.n != 2 or len(plant.input_names) != 1:
        simple = [n for n in plants.NAMES if plants.get(n).n == 2 and len(plants.get(n).input_names) == 1]
        raise ConfigError(f"rig.plant: the rig has two encoders and one motor; {config.rig.plant!r} has "
                          f"{plant.n} coordinates and {len(plant.input_names)} inputs (choose {', '.join(simple)})")
    try:
        plant.param_vector(config.rig.params)
    except (KeyError, ValueError) as exc:
        raise ConfigError(f"rig.params: {exc.args[0]}") from None
    try:
        plant.initial_state(config.rig.initial)
    except KeyError as exc:
        raise ConfigError(f"rig.initial: {exc.args[0]}") from None
    if config.driver.force_limit_n > config.driver.hard_limit_n:
        raise ConfigError(f"driver.force_limit_n: {config.driver.force_limit_n} exceeds driver.hard_limit_n "
                          f"{config.driver.hard_limit_n}")
    if config.faults.corrupt_rate > 0 and config.transport.kind != "serial":
        raise ConfigError("faults.corrupt_rate: byte corruption exists on the serial transport only "
                          "(a CAN controller drops a corrupted frame: use faults.tx_loss_rate)")
    if config.transport.netns and config.transport.interface != "udp_multicast":
        raise ConfigError("transport.netns: a private namespace is only for interface = 'udp_multicast'")
    if config.rig.clock == "lockstep":
        steps = config.rig.internal_hz / config.rig.lockstep_rate_hz
        if abs(steps - round(steps)) > 1e-9:
            raise ConfigError(f"rig.lockstep_rate_hz: {config.rig.lockstep_rate_hz:g} Hz must divide rig.internal_hz "
                              f"({config.rig.internal_hz:g} Hz) into whole steps")
    if config.rig.scenario_clock == "release" and config.rig.hold == "none":
        raise ConfigError("rig.scenario_clock = 'release' needs a hold (rig.hold)")
    if config.faults.latency_jitter != "none" and config.faults.latency_jitter_us <= 0:
        raise ConfigError("faults.latency_jitter_us: must be > 0 when faults.latency_jitter is not 'none'")
    for i, event in enumerate(config.scenario):
        key = f"scenario[{i}]"
        if event.kind == "impulse" and event.coordinate and event.coordinate not in plant.q_names:
            raise ConfigError(f"{key}.coordinate: {event.coordinate!r} is not one of {', '.join(plant.q_names)}")
        if event.kind == "param" and event.name not in plant.params:
            raise ConfigError(f"{key}.name: {event.name!r} is not a parameter of {plant.name} "
                              f"({', '.join(plant.params)})")
        if event.kind == "push" and event.duration_s <= 0:
            raise ConfigError(f"{key}.duration_s: a push needs a duration > 0")


def config_from_mapping(document: Mapping[str, Any]) -> HilConfig:
    """Validate a parsed TOML document (a dict) into a :class:`HilConfig`; ConfigError names the bad key."""
    known = set(_SECTIONS) | {"scenario"}
    unknown = sorted(set(document) - known)
    if unknown:
        raise ConfigError(f"unknown section(s) {', '.join(unknown)}; known: {', '.join(sorted(known))}")
    sections = {name: _build(cls, document.get(name, {}), name) for name, cls in _SECTIONS.items()}
    scenario = tuple(_build(ScenarioEvent, item, f"scenario[{i}]")
                     for i, item in enumerate(_array("scenario", document.get("scenario", []))))
    config = HilConfig(scenario=scenario, **sections)
    check_config(config)
    return config


def load_config(path: str | Path) -> HilConfig:
    """Read and validate a HIL config file."""
    try:
        with open(path, "rb") as fh:
            document = tomllib.load(fh)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML: {exc}") from None
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read: {exc.strerror}") from None
    return config_from_mapping(document)


def describe_keys() -> str:
    """Every section and key with its default and allowed range, for ``--help-config``."""
    lines = []
    sections = [*_SECTIONS.items(), ("faults.driver_fault (array)", DriverFaultEvent), ("scenario (array)", ScenarioEvent)]
    for name, cls in sections:
        lines.append(f"[{name}]")
        instance = cls()
        for f in fields(cls):
            if f.name == "driver_fault":
                continue
            spec = f.metadata
            allowed = ""
            if spec.get("choices"):
                allowed = f"one of {', '.join(spec['choices'])}"
            elif spec.get("lo") is not None:
                allowed = f"{spec['lo']} .. {spec['hi']}"
            default = getattr(instance, f.name)
            text = f"  {f.name} = {default!r}"
            lines.append(f"{text:<44} {allowed:<32} {spec.get('doc', '')}".rstrip())
    return "\n".join(lines)
