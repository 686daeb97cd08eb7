"""Safety monitors of the offboard experiment: each a small class with ``check``.

``check(now, ...) -> Violation | None``; the experiment runs the monitors that
apply to the current phase and aborts (land through MAVLink) on the first
violation, logging its reason. Monitors only compare what the loop already
knows (estimates, mocap receive times, the link's heartbeat age, the sent
setpoints); they never talk to the vehicle themselves.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from flightstack.config import SafetyConfig
from planner.config import PoleConfig


@dataclass(frozen=True)
class Violation:
    """A monitor's finding: which monitor, when (s, loop clock), and why (one line)."""

    monitor: str
    t: float
    reason: str
    #: a pilot (or the kill switch) has the vehicle: end without commanding it
    hands_off: bool = False

    def __str__(self) -> str:
        return f"{self.monitor}: {self.reason}"


class GeofenceMonitor:
    """The vehicle must stay inside an axis-aligned box (mocap frame)."""

    name = "geofence"

    def __init__(self, lo, hi) -> None:
        self.lo = np.asarray(lo, dtype=float)
        self.hi = np.asarray(hi, dtype=float)
        self._box = tuple(zip(self.lo.tolist(), self.hi.tolist(), strict=True))

    def check(self, now: float, p) -> Violation | None:
        # in floats: every flying tick runs this (numpy's tests of 3 values cost ~5x)
        p = p.tolist() if isinstance(p, np.ndarray) else [float(c) for c in p]
        (x0, x1), (y0, y1), (z0, z1) = self._box
        x, y, z = p
        if x0 <= x <= x1 and y0 <= y <= y1 and z0 <= z <= z1:
            return None
        if not all(map(math.isfinite, p)):
            return None  # no position is the estimator's and mocap monitors' business
        for i, (c, (lo, hi)) in enumerate(zip(p, self._box, strict=True)):
            if c < lo or c > hi:
                bound = lo if c < lo else hi
                return Violation(
                    self.name,
                    now,
                    f"vehicle {'xyz'[i]} = {c:.2f} m beyond the fence at {bound:.2f} m",
                )
        return None


class TiltMonitor:
    """The vehicle's thrust axis must stay within ``tilt_max`` of the vertical."""

    name = "tilt"

    def __init__(self, tilt_max: float) -> None:
        self.tilt_max = tilt_max

    def check(self, now: float, R) -> Violation | None:
        r33 = float(np.asarray(R)[2, 2])
        if not math.isfinite(r33):
            return None
        tilt = math.acos(max(-1.0, min(1.0, r33)))
        if tilt <= self.tilt_max:
            return None
        return Violation(
            self.name, now, f"vehicle tilt {math.degrees(tilt):.1f} deg > "
            f"{math.degrees(self.tilt_max):.1f} deg"
        )  # fmt: skip


class PoleLostMonitor:
    """While the pole should be on the vehicle: not free, not tilted past the cup, not off it.

    ``tilt_max`` is the cup's limit (``PoleConfig.cup_tilt_limit`` unless the safety
    config narrows it). Judged on the mocap frames themselves (pole axis n and centre,
    vehicle position), so it does not wait for the estimator: "too low" means the
    pole's centre is more than ``low_m`` below where an attached pole of that tilt
    would be (L cos(tilt) above the vehicle), "off" that its lower tip p - L n is
    more than ``gap_m`` from the vehicle; and the estimator must not see it free.
    A frame's verdict counts once it has held in every frame for ``confirm_s`` of
    capture time: one outlier (a marker swapped for a frame) is not a lost pole.
    """

    name = "pole lost"

    def __init__(
        self, pole: PoleConfig, tilt_max: float, low_m: float, gap_m: float, confirm_s: float = 0.0
    ) -> None:
        self.L = pole.L
        self.tilt_max = tilt_max if tilt_max > 0 else pole.cup_tilt_limit
        self.low_m = low_m
        self.gap_m = gap_m
        self.confirm_s = confirm_s
        self._since: float | None = None  # capture time of the first frame of a bad run
        self._last: tuple[float, str] | None = None  # the run's newest: time, reason

    def condition(self, n, p_pole=None, p_vehicle=None) -> str | None:
        """What is wrong in one frame (None: nothing, or nothing to judge)."""
        nx, ny, nz = (float(c) for c in n)
        norm = math.sqrt(nx * nx + ny * ny + nz * nz)
        if not math.isfinite(norm) or norm < 1e-9:
            return None
        nx, ny, nz = nx / norm, ny / norm, nz / norm
        tilt = math.acos(max(-1.0, min(1.0, nz)))
        if tilt > self.tilt_max:
            return (
                f"pole tilt {math.degrees(tilt):.1f} deg beyond the cup's "
                f"{math.degrees(self.tilt_max):.1f} deg"
            )
        if p_pole is None or p_vehicle is None:
            return None
        (px, py, pz), (vx, vy, vz) = (
            [float(c) for c in p_pole],
            [float(c) for c in p_vehicle],
        )
        L = self.L
        gap = math.sqrt((px - L * nx - vx) ** 2 + (py - L * ny - vy) ** 2 + (pz - L * nz - vz) ** 2)
        if not math.isfinite(gap):
            return None
        if gap > self.gap_m:
            return f"pole's lower tip {gap:.2f} m off the vehicle"
        rel, expected = pz - vz, L * math.cos(tilt)
        if rel < expected - self.low_m:
            return f"pole centre {rel:.2f} m above the vehicle, expected {expected:.2f} m"
        return None

    def frame(self, t: float, n, p_pole=None, p_vehicle=None) -> None:
        """One mocap frame (capture time ``t``); a frame with nothing to judge (no pole
        body) neither breaks a bad run nor extends it."""
        if not all(math.isfinite(float(c)) for c in n):
            return
        reason = self.condition(n, p_pole, p_vehicle)
        if reason is None:
            self._since = self._last = None
            return
        if self._since is None:
            self._since = t
        self._last = (t, reason)

    def check(self, now: float, mode: str | None) -> Violation | None:
        """The verdict after the frames so far, and the estimator's ``mode``."""
        if mode == "free":
            return Violation(self.name, now, "the estimator sees the pole in free flight")
        last = self._last
        if last is not None and last[0] - self._since >= self.confirm_s - 1e-9:
            return Violation(self.name, now, last[1])
        return None

    def reset(self) -> None:
        self._since = self._last = None


class EstimatorMonitor:
    """The estimator's own divergence verdict (``PoleVehicleEstimator.diverged``)."""

    name = "estimator divergence"

    def check(self, now: float, divergence) -> Violation | None:
        if not divergence:
            return None
        reason = getattr(divergence, "reason", "") or "estimate diverged"
        return Violation(self.name, now, reason)


class MocapSilenceMonitor:
    """Frames must keep arriving: gap since the last received frame <= ``max_gap``."""

    name = "mocap silence"

    def __init__(self, max_gap: float) -> None:
        self.max_gap = max_gap
        self.last: float | None = None

    def frame(self, t_receive: float) -> None:
        self.last = t_receive if self.last is None else max(self.last, t_receive)

    def resume(self, now: float) -> None:
        """The loop was stalled until ``now``: silence counts again from here."""
        self.frame(now)

    def check(self, now: float) -> Violation | None:
        if self.last is None:
            # Silence counts from the first check: frames take the mocap latency
            # to arrive after the sim clock starts.
            self.last = now
        gap = now - self.last
        if gap <= self.max_gap:
            return None
        return Violation(
            self.name,
            now,
            f"no mocap frame for {gap * 1000:.0f} ms (> {self.max_gap * 1000:.0f} ms)",
        )


class LinkLossMonitor:
    """The vehicle must not fall silent for longer than ``timeout``.

    Silence is the age of the newest message from the vehicle: its HEARTBEAT or
    its 50 Hz telemetry. A HEARTBEAT alone comes once a second, so one lost or
    late heartbeat would already exceed a 1 s timeout on a healthy lossy link;
    the telemetry keeps the verdict to what the issue means, a dead link.
    """

    name = "link loss"

    def __init__(self, timeout: float) -> None:
        self.timeout = timeout

    def check(
        self, now: float, heartbeat_age: float, telemetry_age: float = math.inf
    ) -> Violation | None:
        age = min(heartbeat_age, telemetry_age)
        if age <= self.timeout:
            return None
        return Violation(
            self.name, now, f"no message from the vehicle for {age:.2f} s (> {self.timeout:g} s)"
        )


#: PX4 modes a safety pilot's RC switch selects: the pilot flies, we must not.
PILOT_MODES = frozenset({"MANUAL", "STABILIZED", "ACRO", "ALTCTL", "POSCTL"})


class ModeMonitor:
    """The vehicle must stay in the mode we put it in, and armed.

    ``expect(now, mode)`` after the vehicle acknowledged our switch. Its HEARTBEAT
    confirms the mode at most a second later (PX4 sends it at 1 Hz); until then an
    older heartbeat may still show the mode before (a late or reordered one), so
    only a heartbeat *after* the confirmation can show that someone else changed it:
    a safety pilot's RC switch (:data:`PILOT_MODES`: hands off, the pilot flies),
    the autopilot's own failsafe or a ground station (AUTO modes), the kill switch
    (disarmed in flight). An acknowledged switch never confirmed within
    ``confirm_s`` is a violation too: the vehicle is not flying what we send (hands off
    if it reports a pilot's mode).
    """

    name = "mode"

    def __init__(self, confirm_s: float = 3.0) -> None:
        self.confirm_s = confirm_s
        self.expected: str | None = None
        self.since = -math.inf
        self.confirmed = False

    def expect(self, now: float, mode: str) -> None:
        self.expected, self.since, self.confirmed = mode, now, False

    def stop(self) -> None:
        """Expect nothing more (someone else flies the vehicle now)."""
        self.expected = None

    def check(self, now: float, mode: str, armed: bool, heartbeat_t: float) -> Violation | None:
        if self.expected is None:
            return None
        if not self.confirmed:
            if heartbeat_t >= self.since and mode == self.expected and armed:
                self.confirmed = True
            elif now - self.since > self.confirm_s:
                # a pilot's mode (or a disarm) is the pilot's vehicle, confirmed or not
                pilot = mode in PILOT_MODES or not armed
                return Violation(
                    self.name, now, f"the vehicle acknowledged {self.expected} but reports "
                    f"{mode}{'' if armed else ', disarmed'} {now - self.since:.1f} s later"
                    + (": hands off" if pilot else ""), hands_off=pilot,
                )  # fmt: skip
            return None
        if not armed:
            return Violation(
                self.name, now, "the vehicle was disarmed in flight (a kill switch or its "
                "autopilot): hands off", hands_off=True
            )  # fmt: skip
        if mode == self.expected:
            return None
        if mode in PILOT_MODES:
            return Violation(
                self.name,
                now,
                f"a pilot took over ({self.expected} -> {mode}): hands off",
                hands_off=True,
            )
        return Violation(
            self.name, now, f"the vehicle left {self.expected} for {mode} (its failsafe or "
            "a ground station)"
        )  # fmt: skip


class SaturationMonitor:
    """Setpoints may saturate briefly, not for longer than ``max_duration``."""

    name = "saturation"

    def __init__(self, max_duration: float) -> None:
        self.max_duration = max_duration
        self.since: float | None = None

    def reset(self) -> None:
        self.since = None

    def check(self, now: float, saturated: bool) -> Violation | None:
        if not saturated:
            self.since = None
            return None
        if self.since is None:
            self.since = now
        if now - self.since <= self.max_duration:
            return None
        return Violation(
            self.name, now, f"setpoints saturated for {now - self.since:.2f} s "
            f"(> {self.max_duration:g} s)"
        )  # fmt: skip


@dataclass
class Monitors:
    """All monitors of one experiment, built from the configs."""

    geofence: GeofenceMonitor
    tilt: TiltMonitor
    pole: PoleLostMonitor
    estimator: EstimatorMonitor
    mocap: MocapSilenceMonitor
    link: LinkLossMonitor
    saturation: SaturationMonitor
    mode: ModeMonitor = field(default_factory=ModeMonitor)
    divergence_checks: bool = True

    @classmethod
    def from_config(cls, cfg: SafetyConfig, pole: PoleConfig, heartbeat_timeout_s: float):
        return cls(
            geofence=GeofenceMonitor(cfg.fence_min, cfg.fence_max),
            tilt=TiltMonitor(cfg.tilt_max),
            pole=PoleLostMonitor(
                pole, cfg.pole_tilt_max, cfg.pole_low_m, cfg.pole_gap_m, cfg.pole_confirm_s
            ),
            estimator=EstimatorMonitor(),
            mocap=MocapSilenceMonitor(cfg.mocap_silence_s),
            link=LinkLossMonitor(heartbeat_timeout_s),
            saturation=SaturationMonitor(cfg.saturation_max_s),
            divergence_checks=cfg.divergence_checks,
        )
