"""Run-log message types of the offboard experiment (``run.mcap``).

Topics written by :mod:`flightstack.experiment`:

- ``/setpoint``: :class:`flightstack.telemetry.Setpoint`, every rate + thrust
  setpoint as sent (FLU rates rad/s, ``a_q`` m/s^2, normalised ``thrust``,
  ``phase``); the link builds it, the experiment fills ``phase``.
- ``/control/throw``: :class:`ThrowTracking`, the plan against the flown 2D state.
- ``/control/recover``: :class:`RecoveryPlan`, the recovery reference chosen at the release.
- ``/timing/loop``: :class:`LoopTiming`, per-tick compute time.
- ``/experiment/result``: :class:`ExperimentResult`, once at the end.
- ``/events`` (``RunLogger.event``): ``phase <name>`` at every transition,
  ``release``, ``abort: <reason>``, the estimator's and the link's notices.
- ``/tf``, ``/scene``: ``runlog.foxglove`` frame transforms and the 3D scene.
- ``/mocap/<body>``, ``/estimate/vehicle``, ``/estimate/pole``, ``/telemetry/<msg>``:
  the mocap client's, the estimator's and the link's own record types.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import ClassVar

from flightstack.telemetry import Setpoint
from runlog import Message

__all__ = ["ExperimentResult", "LoopTiming", "RecoveryPlan", "Setpoint", "ThrowTracking"]


@dataclass
class ThrowTracking(Message):
    """The throw: plan state at ``t_rel`` against the flown state, 2D model (51)-(60)."""

    SCHEMA_NAME: ClassVar[str] = "pole_acrobatics.ThrowTracking"
    TOPIC: ClassVar[str] = "/control/throw"
    t: float = field(metadata={"unit": "s"})
    t_rel: float = field(metadata={"unit": "s", "description": "time since the throw began"})
    plan: list[float] = field(
        metadata={"description": "x_q, z_q, vx_q, vz_q, theta, alpha, alpha_dot of the plan"}
    )
    flown: list[float] = field(metadata={"description": "the same, estimated"})
    u_ff: list[float] = field(metadata={"description": "feed-forward (a_q, Omega_y)"})
    u: list[float] = field(metadata={"description": "commanded (a_q, Omega_y)"})


@dataclass
class RecoveryPlan(Message):
    """The recovery reference chosen at the release (quintic to rest at ``target``)."""

    SCHEMA_NAME: ClassVar[str] = "pole_acrobatics.RecoveryPlan"
    TOPIC: ClassVar[str] = "/control/recover"
    t: float = field(metadata={"unit": "s"})
    start: list[float] = field(metadata={"unit": "m"})
    target: list[float] = field(metadata={"unit": "m"})
    duration: float = field(metadata={"unit": "s"})
    clearance: float | None = field(
        metadata={"unit": "m", "description": "least distance to the predicted pole path"}
    )


@dataclass
class LoopTiming(Message):
    """One control tick: how long the loop body took (wall clock)."""

    SCHEMA_NAME: ClassVar[str] = "pole_acrobatics.LoopTiming"
    TOPIC: ClassVar[str] = "/timing/loop"
    t: float = field(metadata={"unit": "s", "description": "tick time, loop clock"})
    tick: int
    compute_ms: float = field(metadata={"unit": "ms", "description": "tick start to setpoint sent"})
    frames: int = field(metadata={"description": "mocap frames processed this tick"})
    frame_to_setpoint_ms: float | None = field(
        metadata={
            "unit": "ms",
            "description": "newest frame's receive (wall) to this tick's setpoint sent",
        }
    )
    phase: str
    delay_ms: float = field(
        default=0.0, metadata={"unit": "ms", "description": "uplink delay compensated"}
    )


@dataclass
class ExperimentResult(Message):
    """How the experiment ended (``/experiment/result``)."""

    SCHEMA_NAME: ClassVar[str] = "pole_acrobatics.ExperimentResult"
    TOPIC: ClassVar[str] = "/experiment/result"
    t: float = field(metadata={"unit": "s"})
    outcome: str = field(metadata={"description": "'success' or 'abort'"})
    reason: str
    last_phase: str
    throw_start: float | None = field(metadata={"unit": "s"})
    release: float | None = field(metadata={"unit": "s", "description": "release detected"})
    ticks: int
    compute_ms_p99: float | None = field(metadata={"unit": "ms"})
