"""``flightstack check``: is everything ready to fly? Nothing is armed, nothing commanded.

What ``fly`` would trip over, found on the ground in a few seconds: the vehicle's
link (PX4 heartbeat, its round trip), the parameters the flight relies on
(``MPC_THR_HOVER`` against vehicle.toml's thrust mapping, ``COM_OF_LOSS_T``), the
motion capture (server, the estimator's rigid bodies by name, their tracking, frame
rate, drops, latency, noise against the estimator's), where the vehicle and pole
stand (inside the geofence, pole on its cup), and whether the vehicle fuses the
pose we forward as ODOMETRY (as ``fly`` does, for the whole listening time).

Each check is a :class:`Check` with PASS, WARN (flyable, but look), FAIL (``fly``
would abort or fly wrong) or SKIP (what it needs failed first).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

from flightstack.clock import MocapPhaseLock
from flightstack.control.footprint import fence_problems, throw_origin, throw_sweep
from flightstack.errors import FlightstackError
from flightstack.preflight import StillNoiseMeter, noise_warning
from planner import frames

PASS, WARN, FAIL, SKIP = "PASS", "WARN", "FAIL", "SKIP"

#: MPC_THR_HOVER this far from vehicle.toml's hover thrust: the mapping is off
HOVER_THRUST_TOL = 0.02
#: the link's TIMESYNC round trip beyond this: the loop flies on old telemetry
ROUND_TRIP_WARN_S = 0.02
#: capture-to-here latency beyond this (a lab under Motive: ~30 ms): the estimator
#: predicts far ahead
MOCAP_LATENCY_WARN_S = 0.05
#: frames dropped beyond this fraction
DROPS_WARN = 0.01
#: ATTITUDE below this rate: ``analyze`` cannot fit the rate loop's lag
ATTITUDE_RATE_WARN_HZ = 20.0


@dataclass(frozen=True)
class Check:
    name: str
    status: str
    detail: str

    def line(self) -> str:
        return f"{self.status:<4}  {self.name:<18} {self.detail}"


def failed(checks: list[Check]) -> list[Check]:
    return [c for c in checks if c.status == FAIL]


def check_all(
    cfgs, link, mocap, listen_s: float = 2.0, timeout_s: float = 5.0, plan=None
) -> list[Check]:
    """Every check, in the order an experimenter reads them. ``link`` (pymavlink
    backend) and ``mocap`` are unconnected; both are left open (the caller closes).
    With ``plan``: whether its throw from where the vehicle stands fits the geofence."""
    out: list[Check] = []
    vehicle_ok = _check_vehicle(link, timeout_s, out)
    if vehicle_ok:
        _check_params(link, cfgs.vehicle, out)
        _check_round_trip(link, out)
        out.insert(0, _vehicle_state(link))
    else:
        for name in ("MPC_THR_HOVER", "COM_OF_LOSS_T", "link round trip"):
            out.append(Check(name, SKIP, "no vehicle"))
    if plan is not None:
        out.append(_check_plan_inner_loop(cfgs.vehicle, plan))
    mocap_ok = _check_mocap_server(mocap, timeout_s, out)
    est = cfgs.experiment.estimator
    bodies = (est.vehicle_body, est.pole_body)
    if mocap_ok:
        mocap_ok = _check_body_names(mocap, bodies, out)
    if not mocap_ok:
        names = ["mocap frames", "tracking", "mocap latency", "mocap noise", "vehicle position",
                 "pole on vehicle"]  # fmt: skip
        if plan is not None:
            names += ["catch point", "throw in geofence"]
        for name in [*names, "external vision"]:
            out.append(Check(name, SKIP, "no motion capture bodies"))
        if vehicle_ok:
            _check_attitude_rate(link, link.stats.received.get("ATTITUDE", 0), 0.0, out)
            _check_battery(cfgs, link, out)
            _check_rc(link, out)
        return out
    listened = _listen(cfgs, link if vehicle_ok else None, mocap, bodies, listen_s)
    _check_frames(cfgs, mocap, listened, out)
    _check_tracking(bodies, listened, out)
    _check_latency(listened, out)
    _check_noise(cfgs, listened, out)
    p_vehicle = _check_position(cfgs, listened, out)
    if plan is not None:
        _check_throw_room(cfgs, plan, p_vehicle, out)
    if vehicle_ok:
        if link.state.vision_ok:
            out.append(Check("external vision", PASS, "SYS_STATUS: the vehicle fuses our ODOMETRY"))
        else:
            out.append(
                Check(
                    "external vision",
                    WARN,
                    "SYS_STATUS does not report external vision after "
                    f"{listened.seconds:.1f} s of ODOMETRY (PX4: EKF2_EV_CTRL, EKF2_HGT_REF)",
                )
            )
        _check_attitude_rate(link, listened.attitudes, listened.seconds, out)
        _check_battery(cfgs, link, out)
        _check_rc(link, out)
    else:
        out.append(Check("external vision", SKIP, "no vehicle"))
    return out


def _check_rc(link, out: list[Check]) -> None:
    """A safety pilot's RC: PX4 reports the receiver in SYS_STATUS (present, and healthy
    while it hears its transmitter)."""
    ok = link.state.rc_ok
    if ok:
        out.append(Check("safety pilot RC", PASS, "RC receiver healthy: a pilot can switch "
                         "modes or kill (the flight stack then keeps its hands off)"))  # fmt: skip
    else:
        why = "not reported yet" if ok is None else "no RC receiver with a transmitter"
        out.append(Check("safety pilot RC", WARN, f"{why} (SYS_STATUS): nobody can take the "
                         "vehicle over by a switch"))  # fmt: skip


def _check_battery(cfgs, link, out: list[Check]) -> None:
    """SYS_STATUS's charge against ``[safety] battery_min_pct`` (the run checks it again
    before OFFBOARD and before the throw)."""
    link.poll()
    st, least = link.state, cfgs.experiment.safety.battery_min_pct
    if st.battery_pct is None:
        why = "not reported (SYS_STATUS battery_remaining): the run cannot check it"
        out.append(Check("battery", WARN, why))
        return
    volts = "" if st.battery_v is None else f", {st.battery_v:.2f} V"
    if st.battery_pct < least:
        why = f"below [safety] battery_min_pct = {least:g} %: the run would not take OFFBOARD"
        out.append(Check("battery", FAIL, f"{st.battery_pct} %{volts}: {why}"))
        return
    out.append(Check("battery", PASS, f"{st.battery_pct} %{volts} (least {least:g} %)"))


# --------------------------------------------------------------------------- vehicle


def _check_vehicle(link, timeout_s: float, out: list[Check]) -> bool:
    try:
        link.connect(timeout_s)
    except FlightstackError as exc:
        out.append(Check("vehicle", FAIL, str(exc)))
        return False
    return True


def _vehicle_state(link) -> Check:
    """The vehicle's mode, arming and landed state (after some telemetry came in)."""
    link.poll()
    st = link.state
    detail = f"system {link.target_system} (PX4) on {link.url}: {st.flight_mode}, " + (
        "ARMED" if st.armed else "disarmed"
    )
    if st.landed_state != "UNDEFINED":
        detail += f", {st.landed_state.lower().replace('_', ' ')}"
    return Check("vehicle", WARN if st.armed else PASS, detail)


def _check_params(link, vehicle, out: list[Check]) -> None:
    hover = link.read_param("MPC_THR_HOVER")
    ours = float(vehicle.hover_thrust)
    if hover is None:
        out.append(Check("MPC_THR_HOVER", WARN, "not answered (PARAM_REQUEST_READ)"))
    elif abs(hover - ours) > HOVER_THRUST_TOL:
        out.append(
            Check(
                "MPC_THR_HOVER",
                WARN,
                f"{hover:.3f} on the vehicle, vehicle.toml's thrust mapping gives {ours:.3f}: "
                "the mapping is off (the estimator's thrust scale corrects a few percent)",
            )
        )
    else:
        out.append(Check("MPC_THR_HOVER", PASS, f"{hover:.3f} (vehicle.toml {ours:.3f})"))
    loss = link.read_param("COM_OF_LOSS_T")
    if loss is None:
        out.append(Check("COM_OF_LOSS_T", WARN, "not answered (PARAM_REQUEST_READ)"))
        return
    action = link.read_param("COM_OBL_ACT", timeout_s=1.0)  # PX4: 0 Land, 1 Hold, 2 Return
    then = {0: ", then lands", 1: ", then holds", 2: ", then returns"}.get(action, "")
    status = WARN if loss > 1.0 else PASS
    why = ": a dead link leaves the vehicle flying the last setpoint that long" * (loss > 1.0)
    out.append(Check("COM_OF_LOSS_T", status, f"{loss:g} s without setpoints{then}{why}"))


def _check_round_trip(link, out: list[Check]) -> None:
    rtts = link.round_trip()
    if not rtts:
        out.append(Check("link round trip", WARN, "no TIMESYNC answer"))
        return
    med = float(np.median(rtts))
    status = WARN if med > ROUND_TRIP_WARN_S else PASS
    out.append(
        Check("link round trip", status, f"{med * 1000:.1f} ms median (TIMESYNC, {len(rtts)})")
    )


def _check_attitude_rate(link, n: int, seconds: float, out: list[Check]) -> None:
    rate = n / seconds if seconds > 0 else 0.0
    status = PASS if rate >= ATTITUDE_RATE_WARN_HZ else WARN
    why = "" if status == PASS else " (analyze fits the rate loop's lag to it: raise its rate)"
    out.append(Check("ATTITUDE rate", status, f"{rate:.0f} Hz{why}"))


# --------------------------------------------------------------------------- mocap


def _check_mocap_server(mocap, timeout_s: float, out: list[Check]) -> bool:
    try:
        info = mocap.connect(timeout_s)
    except FlightstackError as exc:
        out.append(Check("motion capture", FAIL, str(exc)))
        return False
    app = ".".join(map(str, info.app_version))
    nat = ".".join(map(str, info.natnet_version))
    out.append(Check("motion capture", PASS, f"{info.app_name} {app}, NatNet {nat}"))
    return True


def _check_body_names(mocap, bodies: tuple[str, ...], out: list[Check]) -> bool:
    names = sorted(mocap.body_names.values())
    missing = [b for b in bodies if b not in names]
    if missing:
        listed = ", ".join(repr(n) for n in missing)
        seen = ", ".join(names) or "none"
        out.append(
            Check(
                "rigid bodies",
                FAIL,
                f"{listed} not among Motive's rigid bodies (seen: {seen}); "
                "[estimator] vehicle_body / pole_body name them",
            )
        )
        return False
    out.append(Check("rigid bodies", PASS, ", ".join(bodies)))
    return True


@dataclass
class _Listened:
    frames: list
    seconds: float
    attitudes: int


def _listen(cfgs, link, mocap, bodies, seconds: float) -> _Listened:
    """Take frames (and telemetry) for ``seconds``, forwarding the vehicle's pose as
    ODOMETRY as ``fly`` does (velocity unknown: NaN)."""
    frames_in: list = []
    att0 = link.stats.received.get("ATTITUDE", 0) if link is not None else 0
    nan3 = np.full(3, math.nan)
    t0 = time.monotonic()
    while (now := time.monotonic()) - t0 < seconds:
        new = mocap.poll()
        frames_in.extend(new)
        if link is not None:
            link.poll()
            for f in new:
                vb = f.bodies.get(bodies[0])
                if vb is not None and vb.tracking_valid:
                    link.send_odometry(link.now(), vb.p, vb.q, nan3)
        time.sleep(0.002)
    att = link.stats.received.get("ATTITUDE", 0) - att0 if link is not None else 0
    return _Listened(frames_in, now - t0, att)


def _check_frames(cfgs, mocap, listened: _Listened, out: list[Check]) -> None:
    fs = listened.frames
    if len(fs) < 2:
        out.append(Check("mocap frames", FAIL, f"{len(fs)} frames in {listened.seconds:.1f} s"))
        return
    rate_sp = cfgs.experiment.link.setpoint_rate_hz
    lock = MocapPhaseLock(1.0 / rate_sp)
    for f in fs:
        lock.frame(f.frame_number, f.t_capture)
    span = fs[-1].frame_number - fs[0].frame_number
    rate = 1.0 / lock.frame_period_s if lock.frame_period_s else len(fs) / listened.seconds
    dropped = max(0, span + 1 - len(fs))
    drops = dropped / max(span + 1, 1)
    detail = f"{rate:.0f} Hz, {drops:.1%} dropped ({len(fs)} frames)"
    status = PASS
    if drops > DROPS_WARN:
        status = WARN
    if not lock.locks():
        status = WARN
        detail += (
            f"; the {rate_sp:g} Hz setpoint period is not a whole number of frame periods: "
            "the loop cannot phase-lock to the frames (frame to setpoint latency grows)"
        )
    out.append(Check("mocap frames", status, detail))


def _check_tracking(bodies, listened: _Listened, out: list[Check]) -> None:
    parts, status = [], PASS
    n = len(listened.frames)
    for b in bodies:
        seen = sum(
            1 for f in listened.frames if (p := f.bodies.get(b)) is not None and p.tracking_valid
        )
        parts.append(f"{b} {seen / max(n, 1):.0%}")
        if seen == 0:
            status = FAIL
        elif seen < 0.99 * n and status == PASS:
            status = WARN
    out.append(Check("tracking", status, ", ".join(parts) + " of the frames"))


def _check_latency(listened: _Listened, out: list[Check]) -> None:
    lat = [f.t_receive - f.t_capture for f in listened.frames]
    if not lat:
        out.append(Check("mocap latency", SKIP, "no frames"))
        return
    med = float(np.median(lat))
    status = WARN if med > MOCAP_LATENCY_WARN_S else PASS
    out.append(Check("mocap latency", status, f"{med * 1000:.1f} ms, capture to here (median)"))


def _check_noise(cfgs, listened: _Listened, out: list[Check]) -> None:
    est = cfgs.experiment.estimator
    meter = StillNoiseMeter((est.vehicle_body, est.pole_body))
    for f in listened.frames:
        meter.frame(f)
    noise = meter.noise()
    if noise is None:
        out.append(Check("mocap noise", SKIP, "too few frames"))
        return
    warning = noise_warning(noise, est.noise_pos, est.noise_ang)
    if warning is not None:
        out.append(Check("mocap noise", WARN, warning.removeprefix("mocap noise while still: ")))
        return
    out.append(
        Check(
            "mocap noise",
            PASS,
            f"{noise.pos * 1000:.2f} mm, {math.degrees(noise.ang):.2f} deg per axis "
            f"(estimator {est.noise_pos * 1000:.1f} mm, {math.degrees(est.noise_ang):.2f} deg); "
            "keep the vehicle still while checking",
        )
    )


def _check_position(cfgs, listened: _Listened, out: list[Check]) -> np.ndarray | None:
    """The vehicle in the geofence, the pole on the vehicle; the vehicle's position."""
    est, safety, pole = cfgs.experiment.estimator, cfgs.experiment.safety, cfgs.pole
    last = None
    for f in reversed(listened.frames):
        vb, pb = f.bodies.get(est.vehicle_body), f.bodies.get(est.pole_body)
        if vb is not None and vb.tracking_valid:
            last = (vb, pb if pb is not None and pb.tracking_valid else None)
            break
    if last is None:
        out.append(Check("vehicle position", SKIP, "vehicle not tracked"))
        out.append(Check("pole on vehicle", SKIP, "vehicle not tracked"))
        return None
    vb, pb = last
    p = np.asarray(vb.p, dtype=float)
    lo, hi = np.asarray(safety.fence_min), np.asarray(safety.fence_max)
    where = "(" + ", ".join(f"{x:.2f}" for x in p) + ") m"
    # the balance turns the vehicle to the throw's heading before the throw
    yaw = frames.euler_zyx_from_rotmat(frames.quat_to_rotmat(vb.q))[2]
    heading = cfgs.experiment.throw.heading_deg
    turn = math.degrees(math.remainder(math.radians(heading) - yaw, 2.0 * math.pi))
    facing = f"facing {math.degrees(yaw):.0f} deg, the throw's heading {heading:g} deg"
    if abs(turn) >= 5.0:  # not the mocap's noise (~0.5 deg)
        facing += f" (the balance turns it {turn:+.0f} deg first)"
    if np.all(p >= lo) and np.all(p <= hi):
        out.append(Check("vehicle position", PASS, f"{where}, inside the geofence; {facing}"))
    else:
        out.append(
            Check(
                "vehicle position",
                FAIL,
                f"{where} is outside the geofence [safety] fence_min {tuple(lo)} .. fence_max "
                f"{tuple(hi)}: fly would abort at once",
            )
        )
    if pb is None:
        out.append(Check("pole on vehicle", WARN, f"pole body {est.pole_body!r} not tracked"))
        return p
    n = np.array(frames.quat_axis_z(pb.q))
    gap = float(np.linalg.norm(np.asarray(pb.p, dtype=float) - pole.L * n - p))
    tilt = math.degrees(math.acos(max(-1.0, min(1.0, float(n[2])))))
    detail = f"lower tip {gap * 100:.1f} cm from the vehicle, tilt {tilt:.1f} deg"
    limit = math.degrees(pole.cup_tilt_limit)
    if gap > est.release_gap or tilt > limit:
        out.append(
            Check(
                "pole on vehicle",
                WARN,
                f"{detail}: not standing in its cup (gap <= {est.release_gap * 100:.0f} cm, "
                f"tilt <= {limit:.0f} deg); the balance starts from an attached pole",
            )
        )
    else:
        out.append(Check("pole on vehicle", PASS, detail))
    return p


def _check_plan_inner_loop(vehicle, plan) -> Check:
    """The inner loop the plan was made for against vehicle.toml's (the throw's
    commands are within the bounds for that one only)."""
    mismatch = plan.inner_loop_mismatch(vehicle)
    if mismatch is not None:
        return Check("plan inner loop", WARN, mismatch)
    return Check(
        "plan inner loop",
        PASS,
        f"made for rate_tau {vehicle.rate_tau * 1e3:g} ms, thrust_tau "
        f"{vehicle.thrust_tau * 1e3:g} ms, as vehicle.toml",
    )


def _catch_point(cfgs, plan, origin, out: list[Check]) -> None:
    """Where, from here, the plan's pole comes back down through its height at the
    release (a catcher's, or a catch cup's, place; and nobody's to stand at)."""
    from planner.flight import plan_release_state, predict_flight

    pole, heading = cfgs.pole, math.radians(cfgs.experiment.throw.heading_deg)
    s = plan_release_state(plan, origin, heading)
    height = float(s[2] - pole.L * abs(s[8]))
    f = predict_flight(s, pole, tip_height=height, stop_at_tip=True)
    if f.tip_time is None:
        out.append(Check("catch point", SKIP, "the pole does not come back down through its "
                         f"height at the release ({height:.2f} m)"))  # fmt: skip
        return
    tilt = math.degrees(math.acos(min(1.0, abs(float(f.tip_state[8])))))
    x, y, z = f.tip_position.tolist()
    out.append(Check("catch point", PASS, f"({x:.2f}, {y:.2f}, {z:.2f}) m, {f.tip_time:.2f} s "
                     f"after the release, {tilt:.0f} deg from vertical (a cup takes "
                     f"{math.degrees(pole.cup_tilt_limit):.0f})"))  # fmt: skip


def _check_throw_room(cfgs, plan, p_vehicle, out: list[Check]) -> None:
    """The plan's throw from where the balance would start it, against the geofence
    (as ``fly`` judges it at the balance's start)."""
    if p_vehicle is None:
        out.append(Check("catch point", SKIP, "vehicle not tracked"))
        out.append(Check("throw in geofence", SKIP, "vehicle not tracked"))
        return
    exp = cfgs.experiment
    origin = throw_origin(p_vehicle, float(np.min(plan.state[:, 1])), exp.balance)
    sweep = throw_sweep(
        plan, cfgs.vehicle, cfgs.pole, exp.recover, heading=math.radians(exp.throw.heading_deg)
    )
    fp = sweep.footprint(origin, exp.balance.ground_z)
    vehicle, pole = fence_problems(fp, exp.safety.fence_min, exp.safety.fence_max)
    where = "from (" + ", ".join(f"{x:.2f}" for x in origin) + ") m"
    _catch_point(cfgs, plan, origin, out)
    if vehicle:
        out.append(Check("throw in geofence", FAIL, f"{where}: " + "; ".join(vehicle + pole)))
    elif pole:
        out.append(Check("throw in geofence", WARN, f"{where}: " + "; ".join(pole)))
    else:
        top = max(fp.vehicle_hi[2], fp.pole_hi[2])
        out.append(
            Check(
                "throw in geofence",
                PASS,
                f"{where}: up to z = {top:.2f} m, the pole lands at x = {fp.pole_landing[0]:.2f} m",
            )
        )
