"""``[estimator]`` of ``experiment.toml``: noise, gating, reset and release detection.

Declared with :func:`planner.config.param` like every other config table; the
offboard experiment loads it as the ``[estimator]`` table of
``configs/experiment.toml``. Defaults match the SITL's mocap defaults
(``sitl/mocap.py``: 1 mm position noise per axis, 0.5 deg rotation-vector
noise per body axis, 200 Hz, 30 ms latency).
"""

from __future__ import annotations

from dataclasses import dataclass

from planner.config import param
from planner.errors import ConfigError


@dataclass(frozen=True)
class EstimatorConfig:
    """Vehicle filter and pole EKF settings (the ``[estimator]`` table)."""

    vehicle_body: str = param(
        "vehicle", unit="-", doc="mocap rigid-body name of the vehicle", source="DESIGN.md, NatNet"
    )
    pole_body: str = param(
        "pole", unit="-", doc="mocap rigid-body name of the pole", source="DESIGN.md, NatNet"
    )
    noise_pos: float = param(
        0.001,
        unit="m",
        lo=1e-5,
        hi=0.1,
        doc="mocap position noise std, per axis",
        source="sitl.toml [mocap] noise_pos default (1 mm)",
    )
    noise_ang: float = param(
        0.0087,
        unit="rad",
        lo=1e-5,
        hi=0.2,
        doc="mocap attitude noise std, per body axis (rotation vector)",
        source="sitl.toml [mocap] noise_ang default (0.5 deg)",
    )
    vehicle_accel_noise: float = param(
        0.3,
        unit="m/s^2/sqrt(Hz)",
        lo=1e-3,
        hi=100.0,
        doc="vehicle filter: white acceleration noise density (unmodelled inner-loop lag, drag)",
    )
    vehicle_thrust_scale_noise: float = param(
        0.05,
        unit="1/sqrt(s)",
        lo=0.0,
        hi=10.0,
        doc="vehicle filter: random walk of the thrust scale factor (thrust-curve mismatch)",
    )
    attached_accel_noise: float = param(
        0.3,
        unit="m/s^2/sqrt(Hz)",
        lo=1e-3,
        hi=100.0,
        doc="attached pole EKF: white noise density on (a'', b''), eqs. (47)-(48)",
    )
    free_accel_noise: float = param(
        0.05,
        unit="m/s^2/sqrt(Hz)",
        lo=1e-4,
        hi=100.0,
        doc="free pole EKF: white noise density on the centre's acceleration, eq. (16)",
    )
    free_ang_accel_noise: float = param(
        0.3,
        unit="rad/s^2/sqrt(Hz)",
        lo=1e-4,
        hi=100.0,
        doc="free pole EKF: white noise density on the angular acceleration, eq. (22)",
    )
    gate_probability: float = param(
        0.9999,
        unit="-",
        lo=0.9,
        hi=0.9999999,
        doc="chi-square gate: a measurement whose NIS exceeds this quantile is rejected",
    )
    reset_after: int = param(
        10,
        unit="frames",
        lo=1,
        hi=1000,
        doc="consecutive rejected frames after which a filter is re-initialised",
    )
    release_force: float = param(
        0.0,
        unit="m/s^2",
        lo=-5.0,
        hi=15.0,
        doc="release trigger: estimated normal force per pole mass (3D eq. (63)) below this",
    )
    release_gap: float = param(
        0.04,
        unit="m",
        lo=0.005,
        hi=1.0,
        doc="release fallback: measured lower tip farther than this from the vehicle",
    )
    release_gap_frames: int = param(
        3, unit="frames", lo=1, hi=100, doc="consecutive frames the gap must exceed release_gap"
    )
    release_window: float = param(
        0.15,
        unit="s",
        lo=0.0,
        hi=2.0,
        doc="after a force-triggered release, how long the attached hypothesis is kept",
    )
    release_revert_llr: float = param(
        15.0,
        unit="-",
        lo=1.0,
        hi=1000.0,
        doc="log-likelihood ratio (attached over free) that undoes a force-triggered release",
    )
    max_step: float = param(
        0.01, unit="s", lo=0.001, hi=0.1, doc="largest integration step of the predictions"
    )
    max_extrapolation: float = param(
        0.2,
        unit="s",
        lo=0.02,
        hi=5.0,
        doc="estimate older than this (no accepted frame) counts as diverged",
    )
    max_pos_std: float = param(
        0.1, unit="m", lo=0.001, hi=10.0, doc="pole position std beyond which it counts as diverged"
    )
    divergence_hold: float = param(
        1.0, unit="s", lo=0.0, hi=60.0, doc="how long a reset keeps the diverged flag raised"
    )
    prediction_rate: float = param(
        50.0,
        unit="Hz",
        lo=1.0,
        hi=1000.0,
        doc="rate of the free-flight prediction (apex, tip crossing)",
        source="the seed's catch point was recomputed 50 times a second",
    )
    tip_height_offset: float = param(
        0.0,
        unit="m",
        lo=-10.0,
        hi=10.0,
        doc="tip-crossing height relative to the lower tip's height at release",
    )
    prediction_horizon: float = param(
        3.0, unit="s", lo=0.1, hi=20.0, doc="longest free flight predicted"
    )
    ground: float = param(0.0, unit="m", lo=-10.0, hi=100.0, doc="ground height for the landing")
    land_margin: float = param(
        0.01,
        unit="m",
        lo=0.0,
        hi=1.0,
        doc="free pole whose lowest point is (or within one frame will be) this close to "
        "the ground is at rest on it",
    )
    rest_settle: float = param(
        0.3,
        unit="s",
        lo=0.0,
        hi=5.0,
        doc="after touching the ground the pole may bounce or fall flat: for this long a "
        "rejected frame restarts the resting pole at once, without counting as a reset",
    )
    rest_noise: float = param(
        0.01,
        unit="m/sqrt(s)",
        lo=1e-5,
        hi=1.0,
        doc="random walk of a pole at rest (position, and axis in rad/sqrt(s))",
    )

    jit: bool = param(
        True,
        unit="-",
        doc="compile the estimator's filter steps with the C compiler (~15 s the first time "
        "on a machine, then loaded from ~/.cache/pole-acrobatics/casadi in ~0.4 s); false "
        "uses the numpy path with CasADi's virtual machine for the models (~5x slower); "
        "without a compiler the same functions run in the virtual machine",
    )

    def validate(self) -> None:
        if self.vehicle_body == self.pole_body:
            raise ConfigError(
                f"vehicle_body and pole_body must differ, both are {self.vehicle_body!r}"
            )
