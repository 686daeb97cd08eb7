"""``experiment.toml``: everything the offboard experiment needs beyond the planner's files.

Declared once per field with :func:`planner.config.param` (unit, range, doc,
source) and validated at load time by :func:`planner.config.load_spec`; a bad
file fails with one line naming the file, the field, the value and the range.
Tables: [control], [balance], [throw], [recover], [safety], [mocap], [link]
(the link's own ``LinkConfig``) and [estimator] (the estimator's
``EstimatorConfig``).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import spinwait
from flightstack.estimation.config import EstimatorConfig
from flightstack.link import LinkConfig
from planner.config import (
    PoleConfig,
    VehicleConfig,
    load_planner_configs,
    load_spec,
    param,
    resolve_file,
    section,
)
from planner.errors import ConfigError

# --------------------------------------------------------------------------- control


@dataclass(frozen=True)
class BalanceWeights:
    """LQR weights of the balance (hover) controller, state (p, v, phi, a, b, a', b')."""

    pos_xy: float = param(20.0, unit="1/m^2", lo=0.0, hi=1e6, doc="horizontal position error")
    pos_z: float = param(40.0, unit="1/m^2", lo=0.0, hi=1e6, doc="height error")
    vel_xy: float = param(4.0, unit="s^2/m^2", lo=0.0, hi=1e6, doc="horizontal velocity error")
    vel_z: float = param(4.0, unit="s^2/m^2", lo=0.0, hi=1e6, doc="vertical velocity error")
    tilt: float = param(1.0, unit="1/rad^2", lo=0.0, hi=1e6, doc="roll/pitch error")
    yaw: float = param(5.0, unit="1/rad^2", lo=0.0, hi=1e6, doc="yaw error")
    pole: float = param(100.0, unit="1/m^2", lo=0.0, hi=1e6, doc="pole deflection a, b, eq. (27)")
    pole_rate: float = param(1.0, unit="s^2/m^2", lo=0.0, hi=1e6, doc="pole deflection rates")
    thrust: float = param(0.2, unit="s^4/m^2", lo=1e-6, hi=1e6, doc="thrust input a_q")
    rate: float = param(5.0, unit="s^2/rad^2", lo=1e-6, hi=1e6, doc="body-rate inputs")


@dataclass(frozen=True)
class TrackingWeights:
    """TVLQR weights on the deviation from the plan, 2D state (51)-(60).

    Velocity and pole-rate weights are low on purpose: their estimates carry
    the most noise (~3 cm/s, ~0.05 rad/s per tick), and high gains on them turn
    it into rate commands of several rad/s (tests/flightstack/test_control.py).
    """

    x: float = param(200.0, unit="1/m^2", lo=0.0, hi=1e7, doc="x_q deviation")
    z: float = param(200.0, unit="1/m^2", lo=0.0, hi=1e7, doc="z_q deviation")
    vx: float = param(5.0, unit="s^2/m^2", lo=0.0, hi=1e7, doc="vx_q deviation")
    vz: float = param(5.0, unit="s^2/m^2", lo=0.0, hi=1e7, doc="vz_q deviation")
    theta: float = param(10.0, unit="1/rad^2", lo=0.0, hi=1e7, doc="pitch deviation")
    alpha: float = param(200.0, unit="1/rad^2", lo=0.0, hi=1e7, doc="pole tilt deviation")
    alpha_dot: float = param(1.0, unit="s^2/rad^2", lo=0.0, hi=1e7, doc="pole tilt rate deviation")
    thrust: float = param(0.2, unit="s^4/m^2", lo=1e-6, hi=1e6, doc="thrust correction")
    rate: float = param(1.0, unit="s^2/rad^2", lo=1e-6, hi=1e6, doc="pitch-rate correction")
    final_scale: float = param(
        5.0, unit="-", lo=0.0, hi=1e4, doc="terminal cost = final_scale x stage cost at T"
    )


@dataclass(frozen=True)
class RecoverGains:
    """Gains of the large-angle tracking controller used after the release."""

    pos_wn: float = param(2.5, unit="rad/s", lo=0.1, hi=20.0, doc="position loop natural frequency")
    pos_zeta: float = param(0.9, unit="-", lo=0.2, hi=3.0, doc="position loop damping ratio")
    att_gain: float = param(8.0, unit="1/s", lo=0.5, hi=50.0, doc="attitude error to body rate")
    max_tilt: float = param(0.7, unit="rad", lo=0.05, hi=1.4, doc="largest commanded tilt")


@dataclass(frozen=True)
class ControlConfig:
    """[control]: controller design (the loop rate is [link] setpoint_rate_hz)."""

    model_lag: bool = param(
        True,
        unit="-",
        doc="design the LQRs on the model augmented with the rate and thrust lags",
        source="VehicleConfig.rate_tau, thrust_tau (Hehn & D'Andrea 2011: ~20 ms)",
    )
    command_delay_s: float = param(
        0.0,
        unit="s",
        lo=0.0,
        hi=0.2,
        doc="uplink delay of the setpoints: the loop predicts the state to now + this and "
        "reads the plan there (a Smith-predictor-like compensation)",
    )
    measure_delay: bool = param(
        True,
        unit="-",
        doc="lockstep: use the downlink delay measured from telemetry stamps (sim time) "
        "when larger than command_delay_s (symmetric link faults assumed)",
    )
    max_delay_s: float = param(
        0.1, unit="s", lo=0.0, hi=1.0, doc="largest delay the loop compensates"
    )
    thrust_scale: bool = param(
        True,
        unit="-",
        doc="while the loop flies (balance, throw, recover) divide the thrust it wants by "
        "the estimator's thrust scale k (real / configured thrust curve), so a thrust "
        "curve that is off costs no hover offset and no throw error",
        source="a real vehicle's thrust curve is never exactly known (issue 3)",
    )
    balance: BalanceWeights = section(BalanceWeights)
    throw: TrackingWeights = section(TrackingWeights)
    recover: RecoverGains = section(RecoverGains)


# --------------------------------------------------------------------------- phases


@dataclass(frozen=True)
class OffboardConfig:
    """[offboard]: entering OFFBOARD."""

    stream_s: float = param(
        1.5,
        unit="s",
        lo=0.1,
        hi=10.0,
        doc="stream setpoints this long after arming before asking for OFFBOARD",
        source="PX4 wants about 1 s of stream (COM_OF_LOSS_T docs); margin for real time",
    )


@dataclass(frozen=True)
class BalanceConfig:
    """[balance]: hover with the pole until it has settled, then throw."""

    min_time_s: float = param(2.0, unit="s", lo=0.0, hi=60.0, doc="shortest balance phase")
    ground_z: float = param(0.0, unit="m", lo=-10.0, hi=100.0, doc="ground height, mocap frame")
    ground_clearance_m: float = param(
        0.5,
        unit="m",
        lo=0.0,
        hi=20.0,
        doc="the throw starts high enough that the plan's lowest point keeps this above ground",
    )
    climb_speed: float = param(
        0.3,
        unit="m/s",
        lo=0.01,
        hi=2.0,
        doc="speed of the hover reference moving to the throw start",
    )
    timeout_s: float = param(
        20.0, unit="s", lo=1.0, hi=600.0, doc="abort if not settled within this time"
    )
    settle_time_s: float = param(
        1.0, unit="s", lo=0.0, hi=30.0, doc="criteria must hold continuously this long"
    )
    pos_tol_m: float = param(
        0.05, unit="m", lo=0.001, hi=1.0, doc="position error to the hover point"
    )
    vel_tol: float = param(0.1, unit="m/s", lo=0.001, hi=1.0, doc="vehicle speed")
    pole_tilt_tol: float = param(
        0.015, unit="rad", lo=0.001, hi=0.5, doc="pole tilt from the vertical"
    )
    pole_rate_tol: float = param(0.1, unit="rad/s", lo=0.001, hi=5.0, doc="pole tilt rate")
    yaw_rate: float = param(
        0.5,
        unit="rad/s",
        lo=0.05,
        hi=3.0,
        doc="speed of the hover reference's heading turning to the throw's ([throw] "
        "heading_deg), from wherever the vehicle faced",
    )
    yaw_tol: float = param(0.03, unit="rad", lo=0.001, hi=0.5, doc="heading error to the throw's")
    filter_s: float = param(
        0.2,
        unit="s",
        lo=0.0,
        hi=5.0,
        doc="time constant of the low-pass on the settle quantities (0 = raw)",
    )


@dataclass(frozen=True)
class ThrowPhaseConfig:
    """[throw]: when the release must be seen."""

    release_window_s: float = param(
        0.25,
        unit="s",
        lo=0.0,
        hi=2.0,
        doc="after the plan's T, keep u_T this long waiting for the release, then abort",
    )
    release_lead_s: float = param(
        -1.0,
        unit="s",
        lo=-1.0,
        hi=0.1,
        doc="command the release (least thrust) this long before T; -1: adaptive, from the "
        "thrust lag and the state expected at T so that F_N (64) reaches 0 at T",
    )
    release_earliest_s: float = param(
        0.5, unit="s", lo=0.0, hi=20.0, doc="releases are not accepted before T minus this"
    )
    heading_deg: float = param(
        0.0,
        unit="deg",
        lo=-180.0,
        hi=180.0,
        doc="direction of the throw in the mocap frame, from +x toward +y: the plan's x axis "
        "(the balance turns the vehicle to face it)",
    )


@dataclass(frozen=True)
class RecoverConfig:
    """[recover]: get away from the free pole, decelerate to hover, then land."""

    back_off_m: float = param(
        1.0, unit="m", lo=0.0, hi=5.0, doc="move this far against the throw's heading"
    )
    clearance_m: float = param(
        0.5, unit="m", lo=0.05, hi=5.0, doc="least distance kept to the predicted pole path"
    )
    decel_max: float = param(
        7.0,
        unit="m/s^2",
        lo=0.5,
        hi=15.0,
        doc="peak deceleration of the recovery trajectory (below g - a_q_min)",
    )
    min_duration_s: float = param(1.0, unit="s", lo=0.2, hi=10.0, doc="shortest recovery")
    hover_s: float = param(0.5, unit="s", lo=0.0, hi=30.0, doc="hover after the recovery")
    descend_to_m: float = param(
        1.0,
        unit="m",
        lo=0.2,
        hi=50.0,
        doc="then descend under our control to this height above ground before AUTO.LAND",
    )
    descent_speed: float = param(
        2.0, unit="m/s", lo=0.1, hi=5.0, doc="mean speed of that descent (AUTO.LAND is slower)"
    )
    predict_s: float = param(2.0, unit="s", lo=0.2, hi=10.0, doc="horizon of the pole prediction")
    land_timeout_s: float = param(
        30.0, unit="s", lo=1.0, hi=600.0, doc="abort if not landed and disarmed within this"
    )


# --------------------------------------------------------------------------- safety


@dataclass(frozen=True)
class SafetyConfig:
    """[safety]: limits of the monitors; a violation aborts (land through MAVLink).

    Link loss uses [link] heartbeat_timeout_s (1 s, issue 4).
    """

    fence_min: tuple[float, ...] = param(
        (-5.0, -5.0, -0.5), unit="m", doc="geofence box lower corner (x, y, z), mocap frame"
    )
    fence_max: tuple[float, ...] = param(
        (8.0, 5.0, 12.0), unit="m", doc="geofence box upper corner (x, y, z), mocap frame"
    )
    fence_precheck: bool = param(
        True,
        unit="-",
        doc="at the balance's start, abort if the throw's path (recovery included) from "
        "there leaves the geofence (else the monitor aborts it in flight, pole in the air)",
    )
    tilt_max: float = param(
        1.2, unit="rad", lo=0.1, hi=3.2, doc="largest vehicle tilt (thrust axis from vertical)"
    )
    battery_min_pct: float = param(
        30.0,
        unit="%",
        lo=0.0,
        hi=100.0,
        doc="least battery charge (SYS_STATUS) to take OFFBOARD and to start the throw with "
        "(the throw asks for full thrust); 0 = not checked",
    )
    pole_tilt_max: float = param(
        0.0,
        unit="rad",
        lo=0.0,
        hi=1.5,
        doc="pole lost beyond this tilt while attached; 0 = the pole's cup_tilt_limit",
    )
    pole_low_m: float = param(
        0.15,
        unit="m",
        lo=0.0,
        hi=3.0,
        doc="pole lost when its centre is this much below L cos(tilt) over the vehicle",
    )
    pole_gap_m: float = param(
        0.1,
        unit="m",
        lo=0.01,
        hi=2.0,
        doc="pole lost when its measured lower tip is this far from the vehicle",
    )
    pole_confirm_s: float = param(
        0.03,
        unit="s",
        lo=0.0,
        hi=0.5,
        doc="the pole is lost by tilt, tip or height once every frame has said so for this "
        "long (capture time): an outlier frame is not a lost pole; 0 = the first frame",
        source="a falling pole takes ~0.3 s to clear its cup; OptiTrack swaps markers now and then",
    )
    mocap_silence_s: float = param(
        0.05, unit="s", lo=0.005, hi=5.0, doc="longest gap between mocap frames", source="issue 4"
    )
    saturation_max_s: float = param(
        0.5, unit="s", lo=0.01, hi=10.0, doc="longest run of saturated setpoints"
    )
    divergence_checks: bool = param(
        True, unit="-", doc="abort when the estimator reports divergence"
    )

    def validate(self) -> None:
        if any(lo >= hi for lo, hi in zip(self.fence_min, self.fence_max, strict=True)):
            raise ConfigError(
                f"fence_min = {list(self.fence_min)} must be below "
                f"fence_max = {list(self.fence_max)}"
            )


# --------------------------------------------------------------------------- timing


@dataclass(frozen=True)
class TimingConfig:
    """[timing]: the real-time loop's scheduling (lockstep ignores it)."""

    realtime_priority: int = param(
        0,
        unit="-",
        lo=0,
        hi=99,
        doc="SCHED_FIFO priority of the control loop's thread (0: normal scheduling); "
        "needs root or CAP_SYS_NICE, else a warning event and normal scheduling",
        source="PX4 on Linux runs its loops SCHED_FIFO; bench/README.md: tick jitter",
    )
    busy_wait: bool = param(
        False,
        unit="-",
        doc="poll between ticks instead of sleeping (one CPU busy; the run log is encoded "
        "in the polling; only with 2 or more CPUs), for a machine whose sleeping threads "
        "wake late (on this VM the p99s did not change: its stalls are the host's)",
        source="bench/README.md: real-time demo",
    )

    send_phase_s: float = param(
        0.0007,
        unit="s",
        lo=0.0,
        hi=0.005,
        doc="real time: send each setpoint this long after its tick's scheduled start, "
        "not as soon as it is computed (0): a steady setpoint period for a little latency "
        "(about the tick's compute time; a tick whose command is later sends it at once)",
        source="bench/README.md: twelfth session (jitter p99 0.2-0.6 ms against 0.8-1.3)",
    )

    def polls(self) -> bool:
        """busy_wait, where there is a CPU to spare for it."""
        return self.busy_wait and spinwait.available_cpus() >= 2


@dataclass(frozen=True)
class LogConfig:
    """[log]: the run log (run.mcap)."""

    writer: str = param(
        "thread",
        unit="-",
        choices=("thread", "process"),
        doc="who writes run.mcap: a thread of the loop's process, or a writer process (the "
        "loop's process only encodes the messages; MCAP records, compression and summary run "
        "on another CPU, and the file is finished, summary included, even if the loop's "
        "process is killed; its ~0.1 s start-up competes with a short lockstep flight)",
        source="runlog/sink.py; bench/README.md: tenth session",
    )


# --------------------------------------------------------------------------- mocap


@dataclass(frozen=True)
class MocapClientConfig:
    """[mocap]: the NatNet server (the body names are the estimator's)."""

    server: str = param(
        "127.0.0.1:1510", unit="-", doc="NatNet server host:command port", source="Motive default"
    )
    up_axis: str = param(
        "z", unit="-", choices=("z", "y"), doc="Motive's up axis; 'y' is Motive's own default"
    )
    phase_lock: bool = param(
        True,
        unit="-",
        doc="real time: move the loop's tick schedule to just after a frame's arrival "
        "(when the setpoint period is a whole number of frame periods)",
        source="issue 4: mocap frame to setpoint <= 2 ms",
    )
    phase_lag_s: float = param(
        0.0007,
        unit="s",
        lo=0.0,
        hi=0.01,
        doc="real time, phase lock: a tick starts this long after the frame's arrival "
        "(margin for the frames' arrival jitter; with phase_lag_adapt the most it may be)",
    )
    phase_lag_adapt: bool = param(
        True,
        unit="-",
        doc="real time, phase lock: the lag follows the frames' measured arrival jitter "
        "(99 % of the last 400 frames within it, + 0.1 ms, >= 0.2 ms, <= phase_lag_s)",
        source="bench/README.md: tenth session",
    )
    phase_gain: float = param(
        0.2,
        unit="-",
        lo=0.01,
        hi=1.0,
        doc="real time, phase lock: the share of a tick's phase error (its frame's arrival "
        "against the lag) taken out at that tick, at most 0.2 ms (each correction moves "
        "one setpoint period)",
    )
    late_frame_wait_s: float = param(
        0.0006,
        unit="s",
        lo=0.0,
        hi=0.005,
        doc="real time, phase lock: a tick whose frame is late waits this long at most "
        "for it (adds at most this to the setpoint period; 0 = never wait)",
    )


@dataclass(frozen=True)
class ExperimentConfig:
    """``experiment.toml``: the offboard experiment."""

    control: ControlConfig = section(ControlConfig)
    offboard: OffboardConfig = section(OffboardConfig)
    balance: BalanceConfig = section(BalanceConfig)
    throw: ThrowPhaseConfig = section(ThrowPhaseConfig)
    recover: RecoverConfig = section(RecoverConfig)
    safety: SafetyConfig = section(SafetyConfig)
    mocap: MocapClientConfig = section(MocapClientConfig)
    timing: TimingConfig = section(TimingConfig)
    log: LogConfig = section(LogConfig)
    link: LinkConfig = section(LinkConfig)
    estimator: EstimatorConfig = section(EstimatorConfig)


@dataclass(frozen=True)
class FlightConfigs:
    """Everything ``flightstack fly`` reads."""

    experiment: ExperimentConfig
    vehicle: VehicleConfig
    pole: PoleConfig
    path: Path | None


def load_experiment_config(config: Path | str | None = None, overrides: dict | None = None):
    """Load experiment.toml (plus vehicle.toml, pole.toml) from ``--config DIR|FILE``."""
    path = resolve_file(config, "experiment.toml")
    exp = load_spec(ExperimentConfig, path, overrides)
    planner_cfgs = load_planner_configs(config)
    return FlightConfigs(
        experiment=exp, vehicle=planner_cfgs.vehicle, pole=planner_cfgs.pole, path=path
    )
