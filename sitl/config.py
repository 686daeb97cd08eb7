"""``sitl.toml``: the SITL's own configuration (clock, autopilot, MAVLink, links, injections).

Declared with :func:`planner.config.param` like every other config file, so an
unknown key, a wrong type or an out-of-range value is a one-line
:class:`ConfigError` naming the file, the field and the allowed range. The
physics (``[physics]``, :class:`sitl.world.PhysicsConfig`) and the motion capture
(``[mocap]``, :class:`sitl.mocap.MocapConfig`) tables belong to their modules and
are nested here so that one file configures the whole emulator.

``[[inject]]`` entries are an array of tables, each an :class:`InjectConfig`;
:func:`load_sitl_config` appends the ``--inject`` flags' entries to them.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from pathlib import Path

from mavwire import is_signing_key
from planner.config import build_spec, load_spec, param, resolve_file, section
from planner.errors import ConfigError
from sitl.mocap import MocapConfig
from sitl.world import PhysicsConfig

INJECT_KINDS = (
    "link_loss", "mocap_silence", "pole_push", "mocap_offset", "thrust_loss",
    "pilot_takeover", "kill", "gcs_hold",
)  # fmt: skip


@dataclass(frozen=True)
class ClockConfig:
    """``[clock]``: who owns time and how fast things run."""

    mode: str = param(
        "lockstep",
        unit="-",
        choices=("lockstep", "realtime"),
        doc="lockstep: the SITL owns the clock and waits for setpoints; realtime: wall clock",
    )
    tick_hz: float = param(
        100.0,
        unit="Hz",
        lo=10.0,
        hi=1000.0,
        doc="control tick (SYSTEM_TIME marker) rate; the flightstack's setpoint rate equals it",
    )
    lockstep_timeout_s: float = param(
        0.25,
        unit="s",
        lo=0.001,
        hi=10.0,
        doc="wall time the lockstep clock waits for a tick's setpoint before it runs on",
    )
    lockstep_spin_s: float = param(
        0.002,
        unit="s",
        lo=0.0,
        hi=0.1,
        doc="lockstep: wall time the SITL polls for a tick's setpoint before it sleeps (a "
        "process woken from sleep steps 2-3x slower on a VM); only with 2 or more CPUs; "
        "0 = always sleep",
    )
    lockstep_frames_ahead: bool = param(
        True,
        unit="-",
        doc="lockstep: send each NatNet frame as soon as it is known (right after the tick "
        "marker before its due tick, when the mocap latency is at least a tick), stamped "
        "with its due time as always; a lockstep client takes it at that tick's marker "
        "(flightstack does, and ingests it while it waits). false: with its tick's marker",
    )
    realtime_priority: int = param(
        0,
        unit="-",
        lo=0,
        hi=99,
        doc="real time only: SCHED_FIFO priority of the loop (0: normal scheduling); needs "
        "the right to use it (root or CAP_SYS_NICE), as PX4 SITL on Linux",
    )
    realtime_spin_s: float = param(
        0.0005,
        unit="s",
        lo=0.0,
        hi=0.1,
        doc="real time only: the pacer polls the clock this long before each step instead "
        "of sleeping (>= the step period: never sleeps, one CPU busy; on this VM a step "
        "after a sleep starts up to tens of ms late, see bench/README.md)",
    )
    truth_hz: float = param(
        200.0,
        unit="Hz",
        lo=200.0,
        hi=2000.0,
        doc="least truth log rate: every k-th physics step with k = floor(rate_hz / truth_hz)",
    )


@dataclass(frozen=True)
class AutopilotConfig:
    """``[autopilot]``: the PX4-like commander and its internal position controller."""

    com_of_loss_t: float = param(
        1.0,
        unit="s",
        lo=0.1,
        hi=60.0,
        doc="COM_OF_LOSS_T: setpoint silence that ends OFFBOARD",
        source="PX4 default 1.0 s",
    )
    offboard_loss_action: str = param(
        "hold",
        unit="-",
        choices=("hold", "land"),
        doc="COM_OBL_ACT: what the vehicle does when the offboard stream is lost",
        source="DESIGN.md: position hold by default",
    )
    offboard_min_stream_s: float = param(
        1.0,
        unit="s",
        lo=0.0,
        hi=10.0,
        doc="how long setpoints must have streamed (> 2 Hz) before OFFBOARD is accepted",
        source="DESIGN.md: PX4 wants about 1 s of stream",
    )
    hold_needs_vision: bool = param(
        True,
        unit="-",
        doc="an offboard-loss hold without external vision (no position) lands instead",
        source="DESIGN.md / PX4: position hold; Land when there is no position",
    )
    stream_max_gap_s: float = param(
        0.5,
        unit="s",
        lo=0.01,
        hi=5.0,
        doc="a gap longer than this breaks the setpoint stream (2 Hz minimum rate)",
        source="PX4 offboard: setpoints faster than 2 Hz",
    )
    pos_kp: float = param(
        4.0, unit="1/s^2", lo=0.1, hi=50.0, doc="hold/land controller position gain"
    )
    pos_kd: float = param(
        3.0, unit="1/s", lo=0.1, hi=50.0, doc="hold/land controller velocity gain"
    )
    pos_ki: float = param(
        1.0, unit="1/s^3", lo=0.0, hi=20.0, doc="integral gain on height (thrust mismatch)"
    )
    att_gain: float = param(
        8.0, unit="1/s", lo=0.5, hi=50.0, doc="tilt error to body-rate command gain"
    )
    max_tilt: float = param(
        0.5, unit="rad", lo=0.05, hi=1.2, doc="largest tilt the internal controller commands"
    )
    land_speed: float = param(
        0.6, unit="m/s", lo=0.1, hi=3.0, doc="AUTO.LAND descent rate", source="PX4 MPC_LAND_SPEED"
    )
    hte_tau_s: float = param(
        2.0,
        unit="s",
        lo=0.0,
        hi=30.0,
        doc="time constant of the hover thrust estimate (real / configured thrust curve, "
        "from the specific force while flying; the internal controller divides by it; "
        "0 = off)",
        source="PX4 MPC_USE_HTE (hover thrust estimator, on by default)",
    )
    land_ki: float = param(
        2.0,
        unit="1/s^2",
        lo=0.0,
        hi=20.0,
        doc="AUTO.LAND integral gain on the descent-rate error (absorbs what the hover "
        "thrust estimate has not: a thrust curve that is off can stop a P-only descent)",
        source="PX4 MPC_Z_VEL_I_ACC (2.0)",
    )
    auto_disarm_s: float = param(
        1.0,
        unit="s",
        lo=0.1,
        hi=30.0,
        doc="time on the ground after which a landed vehicle disarms",
        source="PX4 COM_DISARM_LAND",
    )
    vision_timeout_s: float = param(
        0.5,
        unit="s",
        lo=0.05,
        hi=10.0,
        doc="ODOMETRY / VISION_POSITION_ESTIMATE silence after which vision is reported lost",
    )
    battery_start_pct: float = param(
        100.0, unit="%", lo=0.0, hi=100.0, doc="battery charge at start (SYS_STATUS)"
    )
    battery_hover_min: float = param(
        10.0,
        unit="min",
        lo=0.1,
        hi=600.0,
        doc="hover time on a full battery; it drains in proportion to the thrust while armed",
    )
    rc_receiver: bool = param(
        True,
        unit="-",
        doc="an RC receiver with a safety pilot's transmitter on (SYS_STATUS RC bits)",
    )
    battery_cells: int = param(
        4, unit="-", lo=1, hi=14, doc="LiPo cells: 4.2 V each full, 3.5 V empty (SYS_STATUS)"
    )


@dataclass(frozen=True)
class MavlinkConfig:
    """``[mavlink]``: links, identity, streams and signing."""

    url: str = param(
        "udpout:127.0.0.1:14540",
        unit="-",
        doc="offboard link of vehicle 1 (udpout:HOST:PORT or udpin:HOST:PORT); vehicle i adds i-1",
        source="PX4 SITL offboard API port 14540",
    )
    gcs_url: str = param(
        "", unit="-", doc="optional ground-station link of vehicle 1 (empty: none)"
    )
    signing_key: str = param(
        "",
        unit="-",
        doc="MAVLink 2 signing secret as 64 hex digits (empty: signing off)",
    )
    heartbeat_hz: float = param(1.0, unit="Hz", lo=1.0, hi=10.0, doc="HEARTBEAT rate (sim time)")
    attitude_hz: float = param(
        50.0, unit="Hz", lo=0.0, hi=250.0, doc="ATTITUDE and ATTITUDE_QUATERNION rate"
    )
    position_hz: float = param(
        50.0, unit="Hz", lo=0.0, hi=250.0, doc="LOCAL_POSITION_NED and ODOMETRY rate"
    )
    global_position_hz: float = param(
        10.0, unit="Hz", lo=0.0, hi=100.0, doc="GLOBAL_POSITION_INT rate"
    )
    status_hz: float = param(
        2.0, unit="Hz", lo=0.0, hi=50.0, doc="SYS_STATUS and EXTENDED_SYS_STATE rate"
    )
    home_hz: float = param(0.5, unit="Hz", lo=0.0, hi=10.0, doc="HOME_POSITION rate")
    home_lat_deg: float = param(
        47.397742,
        unit="deg",
        lo=-90.0,
        hi=90.0,
        doc="latitude of the local origin",
        source="PX4 SITL default home",
    )
    home_lon_deg: float = param(
        8.545594,
        unit="deg",
        lo=-180.0,
        hi=180.0,
        doc="longitude of the local origin",
        source="PX4 SITL default home",
    )
    home_alt_m: float = param(
        488.0, unit="m", lo=-500.0, hi=9000.0, doc="AMSL altitude of the local origin"
    )

    def validate(self) -> None:
        key = self.signing_key
        if key and not is_signing_key(key):
            raise ConfigError(f"signing_key must be 64 hex digits (32 bytes), got {len(key)} chars")


@dataclass(frozen=True)
class LinkDirectionConfig:
    """One direction of one emulated link; times in sim seconds under lockstep."""

    loss: float = param(0.0, unit="-", lo=0.0, hi=1.0, doc="probability a datagram is lost")
    delay_s: float = param(0.0, unit="s", lo=0.0, hi=2.0, doc="mean one-way delay")
    jitter_s: float = param(
        0.0, unit="s", lo=0.0, hi=1.0, doc="delay standard deviation (truncated at 0)"
    )
    duplicate: float = param(
        0.0, unit="-", lo=0.0, hi=1.0, doc="probability a datagram is delivered twice"
    )
    corrupt: float = param(
        0.0, unit="-", lo=0.0, hi=1.0, doc="probability one byte of a datagram is flipped"
    )


@dataclass(frozen=True)
class LinkFaultsConfig:
    """``[links.<name>]``: ``up`` = client to vehicle, ``down`` = vehicle to client."""

    up: LinkDirectionConfig = section(LinkDirectionConfig)
    down: LinkDirectionConfig = section(LinkDirectionConfig)


@dataclass(frozen=True)
class LinksConfig:
    """``[links]``: faults of the offboard link and of the ground-station link."""

    offboard: LinkFaultsConfig = section(LinkFaultsConfig)
    gcs: LinkFaultsConfig = section(LinkFaultsConfig)


@dataclass(frozen=True)
class InjectConfig:
    """One ``[[inject]]`` entry; ``t`` is sim seconds after the first OFFBOARD entry."""

    kind: str = param("link_loss", unit="-", choices=INJECT_KINDS, doc="what to inject")
    t: float = param(0.0, unit="s", lo=0.0, hi=1e6, doc="start, after first OFFBOARD entry")
    dur: float = param(1.0, unit="s", lo=0.0, hi=1e6, doc="duration (ignored by pole_push)")
    value: float = param(
        math.nan,
        unit="kind's",
        doc="pole_push: rad/s; mocap_offset: m in x; thrust_loss: thrust scale; "
        "pilot_takeover: the PX4 main mode switched to (NaN: default)",
    )
    vehicle: int = param(1, unit="-", lo=1, hi=32, doc="system id the injection acts on")

    def validate(self) -> None:
        if (
            self.kind == "thrust_loss"
            and not math.isnan(self.value)
            and not (0.0 <= self.value <= 2.0)
        ):
            raise ConfigError(f"thrust_loss value = {self.value} must be a scale in [0, 2]")
        if (
            self.kind == "pilot_takeover"
            and not math.isnan(self.value)
            and self.value not in PILOT_MODES
        ):
            raise ConfigError(
                f"pilot_takeover value = {self.value:g} is not a pilot's PX4 main mode "
                f"({', '.join(f'{k} {v}' for k, v in PILOT_MODES.items())})"
            )


#: Values used when an injection gives none.
INJECT_DEFAULT_VALUE = {
    "link_loss": 0.0,
    "mocap_silence": 0.0,
    "pole_push": 0.5,
    "mocap_offset": 0.1,
    "thrust_loss": 0.5,
    "pilot_takeover": 3.0,  # POSCTL
    "kill": 0.0,
    "gcs_hold": 0.0,
}
#: PX4 main modes a pilot's RC switch selects (``pilot_takeover`` value).
PILOT_MODES = {1: "MANUAL", 2: "ALTCTL", 3: "POSCTL", 7: "STABILIZED"}


@dataclass(frozen=True)
class LogConfig:
    """[log]: the truth log (``--log sitl.mcap``)."""

    writer: str = param(
        "thread",
        unit="-",
        choices=("thread", "process"),
        doc="who writes the truth log: a thread of the SITL's process, or a writer process "
        "(the SITL only encodes the records; MCAP, compression and summary run on another "
        "CPU, and the file is finished even if the SITL is killed)",
    )


@dataclass(frozen=True)
class SitlConfig:
    """``sitl.toml`` as a whole."""

    vehicles: int = param(1, unit="-", lo=1, hi=16, doc="vehicles in the world (sysid 1..N)")
    seed: int = param(0, unit="-", lo=0, hi=2**31 - 1, doc="seed of every random process")
    clock: ClockConfig = section(ClockConfig)
    autopilot: AutopilotConfig = section(AutopilotConfig)
    mavlink: MavlinkConfig = section(MavlinkConfig)
    links: LinksConfig = section(LinksConfig)
    physics: PhysicsConfig = section(PhysicsConfig)
    mocap: MocapConfig = section(MocapConfig)
    log: LogConfig = section(LogConfig)
    inject: tuple[InjectConfig, ...] = field(default_factory=tuple)

    def validate(self) -> None:
        rate = self.physics.rate_hz
        tick = self.clock.tick_hz
        if tick > rate or abs(rate / tick - round(rate / tick)) > 1e-9:
            raise ConfigError(
                f"physics.rate_hz = {rate:g} must be a whole multiple of clock.tick_hz = {tick:g}"
            )


def load_sitl_config(
    path: Path | str | None, overrides: dict | None = None, inject: list[dict] | None = None
) -> SitlConfig:
    """Load ``sitl.toml`` (``None``: defaults), apply ``overrides``, append ``inject`` entries."""
    cfg = load_spec(SitlConfig, path, overrides)
    where = str(path) if path is not None else "<defaults>"
    extra = tuple(
        build_spec(InjectConfig, e, f"--inject #{i + 1}") for i, e in enumerate(inject or [])
    )
    for inj in cfg.inject + extra:
        if inj.vehicle > cfg.vehicles:
            raise ConfigError(
                f"{where}: inject {inj.kind} targets vehicle {inj.vehicle}, "
                f"but there are {cfg.vehicles}"
            )
    return dataclasses.replace(cfg, inject=cfg.inject + extra)


def find_sitl_config(config: Path | str | None) -> Path | None:
    """``sitl.toml`` from a ``--config DIR|FILE`` argument (see :func:`resolve_file`)."""
    return resolve_file(config, "sitl.toml")
