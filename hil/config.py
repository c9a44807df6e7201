"""The HIL rig's configuration (TOML), validated at load with errors that name the key.

Every key has a default that suits the book's cart-pole rig, so a file only
says what differs; unknown keys are errors (a typo must never silently fall
back to a default). The sections and their keys are documented in docs/hil.md
and by ``python -m hil --help-config``; example files are in hil/examples/.
"""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Annotated, Any, Literal, Mapping, get_args, get_origin

from pydantic import Field, ValidationError
from pydantic.dataclasses import dataclass

from firmware_protocol import FaultFlags
from firmware_protocol.driver_rules import BOOT_LIMITS_CONFIG, MOTOR_FORCE_LIMIT_N
from firmware_protocol.encoder_scales import DEFAULT_CART_COUNTS_PER_METRE, DEFAULT_PEND_COUNTS_PER_REV


class ConfigError(ValueError):
    """A configuration value that is unknown, mistyped or out of range; the message names the key."""


# pydantic validates every key, strictly (TOML has real types: "3" is not a number, true
# is not 1); unknown keys are errors (a typo must never silently fall back to a default).
_TOML = {"strict": True, "extra": "forbid", "allow_inf_nan": False}


# Faults the scenario may raise in the driver at a given time (the rest are the
# firmware's own: WATCHDOG, ESTOP_COMMAND, CART_LIMIT, VERSION_MISMATCH).
INJECTABLE_FAULTS: tuple[str, ...] = (
    "OVERCURRENT", "ENCODER", "UNDERVOLTAGE", "OVERTEMPERATURE", "ESTOP_INPUT", "CAN_BUS",
)


@dataclass(frozen=True, config=_TOML)
class RigSection:
    plant: str = Field("cartpole", description="plants name with one input and two coordinates")
    node_id: int = Field(0, ge=0, le=63, description="driver node id on the bus")
    internal_hz: float = Field(10_000.0, ge=10_000.0, le=200_000.0, description="fixed RK4 rate")
    pace_chunk_ms: float = Field(
        1.0, ge=0.1, le=50.0, description="longest stretch of plant time integrated in one go without bus traffic")
    initial: Mapping[str, float] | Literal["hanging"] = Field(
        default_factory=dict,
        description="initial state by state name, or \"hanging\": the pendulum down (the plant's hanging state) "
            "with a small random swing (hanging_swing_rad, hanging_rate_rad_s, drawn from initial_seed)")
    hanging_swing_rad: float = Field(0.05, ge=0.0, le=0.5, description="initial = hanging: the swing's angle, uniform +-")
    hanging_rate_rad_s: float = Field(0.1, ge=0.0, le=2.0, description="initial = hanging: its rate, uniform +-")
    initial_seed: int = Field(0, ge=0, le=2**63 - 1, description="initial = hanging: the seed of the random swing")
    params: Mapping[str, float] = Field(default_factory=dict, description="plant parameter overrides")
    hold: Literal["none", "until_driven", "until_enabled"] = Field(
        "none",
        description="a hand holds the plant at `initial` until the controller first drives the motor (a COMMAND with "
            "a force), or until the driver is first ENABLED; SIGUSR1 to the rig releases it at once")
    clock: Literal["wall", "lockstep"] = Field(
        "wall",
        description="wall: rig time follows the wall clock; lockstep: it advances one control period per SYNC")
    lockstep_rate_hz: float = Field(
        1000.0, ge=10.0, le=10_000.0,
        description="clock = lockstep: the host's control rate (one period per SYNC)")
    scenario_clock: Literal["rig", "release", "upright"] = Field(
        "rig", description="scenario times (at_s) count from the rig's start, from the hand's release, or from "
                           "the first SYNC that finds the unactuated angle within UPRIGHT_RAD (0.4 rad) of "
                           "upright, modulo a turn (a rig that swings itself up: the catch)")
    driver: Literal["python", "c"] = Field(
        "python",
        description="the driver firmware: python, the reference (hil/firmware.py); c, the C firmware "
            "(firmware_protocol/c/driver.c) built for this host with cc at first use (docs/firmware.md)")


@dataclass(frozen=True, config=_TOML)
class DriverSection:
    hard_limit_n: float = Field(
        MOTOR_FORCE_LIMIT_N, ge=0.1, le=MOTOR_FORCE_LIMIT_N,
        description="what the motor can give at most, whatever is commanded")
    force_limit_n: float = Field(
        BOOT_LIMITS_CONFIG.force_limit, ge=0.0, le=MOTOR_FORCE_LIMIT_N,
        description="boot value of the SET_LIMITS clamp (reported in LIMITS_CONFIG)")
    lag_ms: float = Field(1.0, ge=0.0, le=1000.0, description="first-order lag time constant, 0 = none")
    deadband_n: float = Field(
        0.0, ge=0.0, le=5.0, description="dead zone: |F| below it gives 0, above it F - sign(F) d")
    brake_damping_n_s_per_m: float = Field(
        30.0, ge=0.0, le=1000.0, description="BRAKE stop action: force -c v of the shorted windings")
    supply_voltage_v: float = Field(24.0, ge=1.0, le=600.0, description="DC bus voltage at no load")
    supply_resistance_ohm: float = Field(0.1, ge=0.0, le=100.0, description="supply sag per ampere")
    force_constant_n_per_a: float = Field(
        7.85, ge=0.01, le=1000.0, description="force per motor ampere (Kt / pulley radius)")
    undervoltage_v: float = Field(
        18.0, ge=0.0, le=600.0, description="bus voltage reported while an injected UNDERVOLTAGE lasts")
    firmware_version: tuple[Annotated[int, Field(ge=0, le=255)], ...] = Field(
        (1, 0, 0), strict=False, min_length=3, max_length=3, description="major, minor, patch")


@dataclass(frozen=True, config=_TOML)
class EncoderSection:
    cart_counts_per_m: float = Field(
        DEFAULT_CART_COUNTS_PER_METRE, ge=100.0, le=1e7, description="linear coordinate counts per metre")
    pend_counts_per_rev: int = Field(
        DEFAULT_PEND_COUNTS_PER_REV, ge=64, le=1 << 20, description="angular coordinate counts per revolution")
    cart_offset_counts: int = Field(0, ge=-(1 << 30), le=1 << 30, description="counts at the plant's zero")
    pend_offset_counts: int = Field(
        0, ge=-(1 << 30), le=1 << 30,
        description="counts at the plant's zero (1024: a rig zeroed hanging, cart-pole)")


@dataclass(frozen=True, config=_TOML)
class TransportSection:
    kind: Literal["can", "serial"] = Field("can")
    interface: Literal["udp_multicast", "socketcan", "virtual"] = Field("udp_multicast")
    channel: str = Field("239.74.163.2", description="multicast group, or socketcan interface")
    port: int = Field(43113, ge=1, le=65535, description="udp_multicast port")
    netns: bool = Field(False, description="udp_multicast: unshare a private network namespace first")
    serial_link: str = Field("", description="serial: also make this symlink to the pty slave")


@dataclass(frozen=True, config=_TOML)
class DriverFaultEvent:
    at_s: float = Field(0.0, ge=0.0, le=1e7)
    fault: Literal[INJECTABLE_FAULTS] = Field("OVERCURRENT")
    duration_s: float = Field(0.0, ge=0.0, le=1e7, description="how long the cause persists")

    @property
    def flag(self) -> FaultFlags:
        return FaultFlags[self.fault]


@dataclass(frozen=True, config=_TOML)
class FaultSection:
    seed: int = Field(1, ge=0, le=2**63 - 1)
    latency_fixed_us: float = Field(0.0, ge=0.0, le=1e6, description="added to every reply")
    latency_jitter: Literal["none", "uniform", "normal"] = Field("none")
    latency_jitter_us: float = Field(
        0.0, ge=0.0, le=1e6, description="uniform: width of [0, w); normal: sigma (negative draws clip to 0)")
    tx_loss_rate: float = Field(0.0, ge=0.0, le=1.0, description="rig -> host frames dropped")
    rx_loss_rate: float = Field(0.0, ge=0.0, le=1.0, description="host -> rig frames dropped")
    duplicate_rate: float = Field(0.0, ge=0.0, le=1.0, description="rig -> host frames sent twice")
    reorder_rate: float = Field(0.0, ge=0.0, le=1.0, description="rig -> host frames held back behind the next")
    corrupt_rate: float = Field(0.0, ge=0.0, le=1.0, description="serial only: frames with one byte flipped")
    glitch_rate: float = Field(0.0, ge=0.0, le=1.0, description="per SENSOR: chance an encoder glitch burst starts")
    glitch_samples: int = Field(3, ge=1, le=10_000, description="SENSORs per burst")
    glitch_counts: int = Field(50, ge=1, le=32767, description="largest wrong-count offset in a burst")
    glitch_channel: Literal["pend", "cart", "both"] = Field("pend")
    driver_fault: tuple[DriverFaultEvent, ...] = Field((), description="array of tables ([[faults.driver_fault]])")
    driver_reboot_at_s: tuple[Annotated[float, Field(ge=0.0, le=1e7)], ...] = Field(
        (), strict=False,
        description="rig times (s, from the rig's start) at which the driver reboots: as at power-up, announced again")


@dataclass(frozen=True, config=_TOML)
class ScenarioEvent:
    at_s: float = Field(0.0, ge=0.0, le=1e7)
    kind: Literal["impulse", "push", "param"] = Field("impulse")
    coordinate: str = Field("", description="impulse: coordinate name, default the unactuated one")
    delta_rate: float = Field(0.0, ge=-1e3, le=1e3, description="impulse: added to the coordinate's rate")
    force_n: float = Field(0.0, ge=-1e3, le=1e3, description="push: external force on the actuated coordinate")
    duration_s: float = Field(0.0, ge=0.0, le=1e7, description="push: how long")
    name: str = Field("", description="param: parameter name")
    value: float = Field(0.0, description="param: new value")


@dataclass(frozen=True, config=_TOML)
class OutputSection:
    truth: str = Field("", description="ground-truth .npz path, '' = none")
    record_steps: bool = Field(False, description="also record every internal step")
    summary: str = Field("", description="summary JSON path, '' = none")


@dataclass(frozen=True, config=_TOML)
class HilConfig:
    rig: RigSection = Field(default_factory=RigSection)
    driver: DriverSection = Field(default_factory=DriverSection)
    encoders: EncoderSection = Field(default_factory=EncoderSection)
    transport: TransportSection = Field(default_factory=TransportSection)
    faults: FaultSection = Field(default_factory=FaultSection)
    scenario: tuple[ScenarioEvent, ...] = ()
    output: OutputSection = Field(default_factory=OutputSection)


_SECTIONS = {"rig": RigSection, "driver": DriverSection, "encoders": EncoderSection,
             "transport": TransportSection, "faults": FaultSection, "output": OutputSection}


def _build(cls: type, table: Any, where: str) -> Any:
    """One table (a section, or an item of an array of tables); ConfigError names the key."""
    if not isinstance(table, Mapping):
        raise ConfigError(f"{where}: expected a table, got {table!r}")
    values = dict(table)
    if cls is FaultSection and "driver_fault" in values:  # strict pydantic takes instances, not tables
        key = f"{where}.driver_fault"
        values["driver_fault"] = tuple(_build(DriverFaultEvent, item, f"{key}[{i}]")
                                       for i, item in enumerate(_array(key, values["driver_fault"])))
    try:
        return cls(**values)
    except ValidationError as exc:
        error = exc.errors(include_url=False)[0]
        head, *rest = error["loc"]
        key = f"{where}.{head}" + "".join(f"[{part}]" for part in rest)
        if error["type"] == "unexpected_keyword_argument":
            raise ConfigError(f"{where}: unknown key {head}; known: {', '.join(cls.__pydantic_fields__)}") from None
        raise ConfigError(f"{key}: {error['msg']}, got {error.get('input')!r}") from None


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
    if config.rig.initial == "hanging":
        if not plant.hanging:
            able = [n for n in plants.NAMES if plants.get(n).hanging]
            raise ConfigError(f"rig.initial: {config.rig.plant!r} has no hanging start (it has one: "
                              f"{', '.join(able)})")
    else:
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
        for key, info in cls.__pydantic_fields__.items():
            if key == "driver_fault":
                continue
            bounds = {type(rule).__name__: rule for rule in info.metadata}
            allowed = ""
            if get_origin(info.annotation) is Literal:
                allowed = f"one of {', '.join(map(str, get_args(info.annotation)))}"
            elif "Ge" in bounds:
                allowed = f"{bounds['Ge'].ge} .. {bounds['Le'].le}"
            text = f"  {key} = {getattr(instance, key)!r}"
            lines.append(f"{text:<44} {allowed:<32} {info.description or ''}".rstrip())
    return "\n".join(lines)


def initial_state(rig: RigSection, plant) -> list[float]:
    """The plant's state at the rig's start: ``rig.initial`` by name, or hanging with a
    small random swing of every hanging coordinate (its angle and its rate), every other
    coordinate at zero and at rest."""
    if rig.initial != "hanging":
        return list(plant.initial_state(rig.initial))
    import random

    draw = random.Random(rig.initial_seed)
    state = {name: 0.0 for name in plant.state_names}  # at rest where it hangs, not the book's start
    state.update(plant.hanging)
    for name, angle in plant.hanging.items():
        state[name] = angle + draw.uniform(-rig.hanging_swing_rad, rig.hanging_swing_rad)
        state[f"{name}_dot"] = draw.uniform(-rig.hanging_rate_rad_s, rig.hanging_rate_rad_s)
    return list(plant.initial_state(state))
