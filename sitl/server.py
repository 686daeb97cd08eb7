"""The SITL main loop: world + autopilots + MAVLink endpoints + NatNet server + truth log.

One control tick (``1 / clock.tick_hz`` of sim time, HELPERS.md "Lockstep protocol"):

1. messages due now are handled (commands, parameters, setpoints), each autopilot
   runs and its command goes to the world (a hover start is released here);
2. physics substeps to the tick's end, split at motion-capture instants and truth
   log instants; link-delayed messages and injections are applied at those splits;
3. at the tick's end ``t_k``: the NatNet frames due, then the MAVLink telemetry due,
   then (lockstep) the SYSTEM_TIME tick marker on every link, past the link faults;
4. lockstep: wait until every vehicle whose client has spoken answers the marker with
   a SET_ATTITUDE_TARGET whose ``time_boot_ms >= round(t_k * 1000)`` (raw arrival,
   so a setpoint the emulated link drops still counts), or ``lockstep_timeout_s``.
   Real time: the substeps are paced on the wall clock and sockets are polled every
   substep.

Before any client has sent anything the lockstep sim does not advance; it sends a
HEARTBEAT every wall second meanwhile. Everything random is seeded from
``SitlConfig.seed``, so the same seed and the same client traffic give the same
truth log.
"""

from __future__ import annotations

import gc
import logging
import math
import os
import threading
import time
from collections import Counter
from pathlib import Path
from typing import Any

from planner.config import PoleConfig, VehicleConfig, to_dict
from runlog import RunLogger, sanitize, to_ns, unix_ns
from sitl.autopilot import MAIN_AUTO, SUB_AUTO_LOITER, Autopilot
from sitl.clock import LockstepWaiter, RealtimePacer
from sitl.config import SitlConfig
from sitl.injection import Action, InjectionSchedule
from sitl.link_faults import FaultyLink
from sitl.mavlink_endpoint import MavlinkEndpoint, offset_url
from sitl.mocap import default_bodies
from sitl.natnet_server import NatNetMocap
from sitl.params import default_params
from sitl.vehicle import MavlinkVehicle
from sitl.world import World

log = logging.getLogger(__name__)


def pole_quaternion(n) -> tuple[float, float, float, float]:
    """Attitude (w, x, y, z) of the pole's rigid body: body z along the axis n, no twist.

    The shortest rotation from e_z to n: axis e_z x n = (-n_y, n_x, 0), angle acos(n_z).
    """
    nx, ny, nz = float(n[0]), float(n[1]), float(n[2])
    s = math.hypot(nx, ny)
    if s < 1e-12:
        return (1.0, 0.0, 0.0, 0.0) if nz > 0 else (0.0, 1.0, 0.0, 0.0)
    half = 0.5 * math.atan2(s, nz)
    k = math.sin(half) / s
    return (math.cos(half), -ny * k, nx * k, 0.0)


def _split_period(rate_hz: float, mocap_hz: float, truth_every: int) -> tuple[int, int] | None:
    """(substeps, captures) after which the lockstep tick's split schedule repeats: both
    rates whole numbers of Hz; None otherwise (the splits are then computed every tick)."""
    if rate_hz != int(rate_hz) or mocap_hz != int(mocap_hz):
        return None
    g = math.gcd(int(rate_hz), int(mocap_hz))
    p = math.lcm(int(rate_hz) // g, truth_every)  # a whole number of captures and truths
    return p, p * int(mocap_hz) // int(rate_hz)


class SitlServer:
    """The emulator; :meth:`run` until :meth:`stop`, ``duration`` or Ctrl-C."""

    def __init__(
        self,
        config: SitlConfig,
        vehicle: VehicleConfig,
        pole: PoleConfig,
        *,
        mavlink_urls: list[str] | None = None,
        gcs_url: str | None = None,
        log_path: str | Path | None = None,
        duration: float | None = None,
        run_meta: dict | None = None,
    ) -> None:
        self.config = config
        self.vehicle_config = vehicle
        self.lockstep = config.clock.mode == "lockstep"
        self.duration = duration
        self.tick_hz = config.clock.tick_hz
        self.rate_hz = config.physics.rate_hz
        self.substeps_per_tick = round(self.rate_hz / self.tick_hz)
        self.truth_every = max(1, int(self.rate_hz // config.clock.truth_hz))  # >= truth_hz
        self._stop = threading.Event()
        self.ticks = 0
        self.stats: Counter[str] = Counter()
        self.world = World(vehicle, pole, config.physics, config.vehicles, config.seed)
        self.mocap: NatNetMocap | None = None
        self.vehicles: list[MavlinkVehicle] = []
        self.logger: RunLogger | None = None
        try:
            self._open(mavlink_urls, gcs_url, log_path, run_meta or {})
        except BaseException:
            self.close()
            raise
        # (vehicle, endpoint, is its offboard link) and the sockets, for the lockstep waits
        self._endpoints = [
            (v, ep, j == 0) for v in self.vehicles for j, ep in enumerate(v.endpoints)
        ]
        self._socket_list = self._sockets()
        self.injections = InjectionSchedule(config.inject)
        self.waiter = LockstepWaiter(
            config.clock.lockstep_timeout_s,
            spin_s=config.clock.lockstep_spin_s,
            background=self._write_one_pending if self.logger is not None else None,
        )
        self.pacer = RealtimePacer(
            spin_s=config.clock.realtime_spin_s,
            background=self._write_one_pending if self.logger is not None else None,
        )
        self._k = 0  # substeps done (mirrors world.t = k / rate)
        self._truth_cache: tuple = (None, None)
        self._after_marker: list = []  # (substep, WorldSample, capture instants) of _step_tick
        self._next_plan: tuple | None = None  # (from k, to k, split points, captures)
        self._split_memo: dict[tuple[int, int, int], tuple] = {}
        self._split_period = _split_period(self.rate_hz, config.mocap.rate_hz, self.truth_every)
        self._vehicle_bodies = ["vehicle"] + [f"vehicle{i + 1}" for i in range(1, config.vehicles)]

    def _open(self, urls, gcs_url, log_path, run_meta) -> None:
        cfg = self.config
        self.mocap = NatNetMocap(cfg.mocap, default_bodies(cfg.vehicles), seed=cfg.seed)
        if self.lockstep:  # requests answered within 1 ms of wall time, not looked for every tick
            self.mocap.request_period_s = 0.001
        urls = list(urls) if urls else [cfg.mavlink.url]
        gcs_url = cfg.mavlink.gcs_url if gcs_url is None else gcs_url
        key = bytes.fromhex(cfg.mavlink.signing_key) if cfg.mavlink.signing_key else None
        hover = cfg.physics.start == "hover"
        unix_offset = None if self.lockstep else time.time() - self.world.t
        for i in range(cfg.vehicles):
            sysid = i + 1
            url = urls[i] if i < len(urls) else offset_url(urls[0], i)
            links = cfg.links
            eps = [
                MavlinkEndpoint(
                    url, sysid, signing_key=key, name=f"offboard{sysid}",
                    link=FaultyLink(links.offboard.up, links.offboard.down, cfg.seed, (sysid, 0)),
                )
            ]  # fmt: skip
            if gcs_url:
                eps.append(
                    MavlinkEndpoint(
                        gcs_url, sysid, signing_key=key, name=f"gcs{sysid}",
                        link=FaultyLink(links.gcs.up, links.gcs.down, cfg.seed, (sysid, 1)),
                    )
                )  # fmt: skip
            params = default_params(
                sysid=sysid,
                com_of_loss_t=cfg.autopilot.com_of_loss_t,
                loss_action=cfg.autopilot.offboard_loss_action,
                hover_thrust=self.vehicle_config.hover_thrust,
            )
            ap = Autopilot(sysid, cfg.autopilot, self.vehicle_config, params, held=hover)
            truth = self.world.vehicle(i)
            mv = MavlinkVehicle(i, ap, params, eps, cfg.mavlink, truth.p, unix_offset=unix_offset)
            if not self.lockstep:
                mv.set_system_time_rate(1.0)
                for ep in eps:
                    ep.count_setpoints = False
            self.vehicles.append(mv)
            self.world.set_armed(i, False)
        self._world_armed = [False] * cfg.vehicles
        self._last_command: list = [None] * cfg.vehicles
        self._world_held = [hover] * cfg.vehicles
        if log_path is not None:
            run = {
                "config": sanitize(to_dict(cfg)),
                "vehicle": to_dict(self.vehicle_config),
                "pole": to_dict(self.world.pole_config),
                "seed": cfg.seed,
                "clock_mode": cfg.clock.mode,
                **run_meta,
            }
            self.logger = RunLogger(
                log_path,
                clock="sim" if self.lockstep else "unix",
                run=run,
                writer=cfg.log.writer,
            )

    # ------------------------------------------------------------------ public API

    @property
    def mavlink_addresses(self) -> list[tuple[str, int]]:
        """Local (host, port) of each vehicle's offboard endpoint."""
        return [v.endpoints[0].local_address for v in self.vehicles]

    @property
    def natnet_address(self) -> tuple[str, int]:
        return self.mocap.address

    def stop(self) -> None:
        """Ask :meth:`run` to finish (thread-safe; the signal handler calls it)."""
        self._stop.set()

    def run(self) -> None:
        """Run until stopped or ``duration`` sim seconds; always closes the log."""
        try:
            self._event(0.0, f"sitl started ({self.config.clock.mode}, seed {self.config.seed})")
            # long-lived objects out of the collector's way: fewer, shorter GC pauses
            # (a full collection over them stalled a real-time step by tens of ms)
            gc.collect()
            gc.freeze()
            if self.lockstep:
                self._wait_first_client()
            else:
                self._realtime_priority()
                self.pacer.start(self.world.t)
            while not self._stop.is_set():
                if self.duration is not None and self.world.t >= self.duration - 1e-9:
                    break
                self._tick()
                if self.lockstep and not self._stop.is_set():
                    self._wait_setpoints()
            self._event(self.world.t, "sitl stopped")
        finally:
            self.close()

    def _realtime_priority(self) -> None:
        prio = self.config.clock.realtime_priority
        if prio <= 0:
            return
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(prio))
        except (OSError, AttributeError) as exc:
            self._event(self.world.t, f"realtime_priority {prio} not granted: {exc}", "WARNING")
        else:
            self._event(self.world.t, f"real-time loop at SCHED_FIFO priority {prio}")

    def summary(self) -> dict[str, Any]:
        """Counters of everything (for tests, benchmarks and the CLI's exit line)."""
        out: dict[str, Any] = {
            "t": self.world.t,
            "ticks": self.ticks,
            "lockstep_timeouts": self.waiter.timeouts,
            # lockstep: waits that stopped polling for the client (spinwait.PollBudget)
            "poll_pauses": getattr(getattr(self.waiter, "poll_budget", None), "pauses", 0),
            **self.stats,
            "vehicles": [],
            "natnet": self.mocap.stats if self.mocap else {},
        }
        for v in self.vehicles:
            out["vehicles"].append(
                {
                    "sysid": v.sysid,
                    "mode": v.ap.mode_name,
                    "armed": v.ap.armed,
                    "setpoints": v.ap.setpoints_received,
                    "setpoints_refused": v.ap.setpoints_refused,
                    "vision_count": v.ap.vision_count,
                    "handler": dict(v.stats),
                    "links": {
                        ep.name: {
                            "endpoint": dict(ep.stats),
                            "up": vars(ep.link.up.stats).copy(),
                            "down": vars(ep.link.down.stats).copy(),
                        }
                        for ep in v.endpoints
                    },
                }
            )
        return out

    def close(self) -> None:
        for v in self.vehicles:
            for ep in v.endpoints:
                ep.close()
        if self.mocap is not None:
            self.mocap.close()
        if self.logger is not None:
            self.logger.close()
            self.logger = None

    # ------------------------------------------------------------------ the tick

    def _tick(self) -> None:
        if self.lockstep:
            # The last tick's survivors (truth records queued for the log writer) out of
            # the collector's reach, as at the start (Experiment._tick says why); a tick
            # makes no reference cycles (measured), and a lockstep run ends with its client.
            gc.freeze()
        k_end = (self.ticks + 1) * self.substeps_per_tick
        t0 = self._k / self.rate_hz
        self._incoming(t0)
        self._autopilots(t0)
        if self._k == 0:
            self._captures(t0)
            self._log_truth(t0)
        if self.lockstep and self._quiet_until(k_end / self.rate_hz):
            self._step_tick(k_end)
        while self._k < k_end:
            k_next = k_end
            if self.lockstep:
                tc = self.mocap.next_capture_time(self._k / self.rate_hz)
                k_next = min(k_next, max(self._k + 1, math.ceil(tc * self.rate_hz - 1e-6)))
                k_next = min(k_next, (self._k // self.truth_every + 1) * self.truth_every)
            else:
                k_next = self._k + 1
                self.pacer.wait_until(self._k / self.rate_hz)
            self._step_to(k_next)
            t = self._k / self.rate_hz
            if not self.lockstep:
                for v in self.vehicles:
                    for ep in v.endpoints:
                        ep.poll(t)
                # Stamp frames with the wall clock's time, as Motive does: after a
                # stall the sim catches up late, and a frame stamped with sim time
                # would hide that delay from the client's latency compensation.
                self.mocap.service(max(t, self.pacer.now()))
            self._incoming(t)
            self._injections(t)
            if not self.lockstep:  # answers go out within a substep
                for v in self.vehicles:
                    v.flush(t)
        self.ticks += 1
        t_end = self._k / self.rate_hz
        self.mocap.service(t_end if self.lockstep else max(t_end, self.pacer.now()))
        for i, v in enumerate(self.vehicles):
            v.send_telemetry(t_end, self._truth(i))
            self._drain_events(v, t_end)
            # lockstep: the tick marker last, in the telemetry's datagram
            v.flush(t_end, marker=self.lockstep)
        self._stamp_before_wait = round(t_end * 1000)
        if self.lockstep:
            self._finish_tick()

    def _step_to(self, k_next: int) -> None:
        n = k_next - self._k
        events = self.world.step(n / self.rate_hz)
        self._k = k_next
        t = self._k / self.rate_hz
        for ev in events:
            self._world_event(ev)
        self._captures(t)
        if self._k % self.truth_every == 0:
            self._log_truth(t)

    def _quiet_until(self, t_end: float) -> bool:
        """Lockstep: nothing can take effect inside the tick up to ``t_end`` (no
        link-delayed message and no injection due), so the tick's splits need no stop."""
        for _, ep, _ in self._endpoints:
            up = ep.link.up
            if len(up) and up.next_due() <= t_end + 1e-12:  # pop_due's tolerance
                return False
        starts = [v.ap.ever_offboard_t for v in self.vehicles if v.ap.ever_offboard_t is not None]
        return not self.injections.any_due(t_end, min(starts) if starts else None)

    def _split_points(self, k_end: int) -> tuple[list[int], list[list[float]]]:
        """The substeps up to ``k_end`` at which the tick's loop stops (capture and truth
        instants, and ``k_end``) and the capture instants its ``_captures`` takes at each,
        computed as that loop computes them (no side effects).

        With whole-number rates the schedule repeats every ``_split_period`` substeps
        (``m_per`` captures): a tick's splits are those of the same phase an earlier
        period, shifted (the capture instants made anew as next_capture_time makes them)."""
        period = self._split_period
        if period is None:
            return self._split_points_of(self._k, k_end, self.mocap.model.next_index)
        p, m_per = period
        k, m = self._k, self.mocap.model.next_index
        c = k // p
        key = (k - c * p, k_end - k, m - c * m_per)
        rate = self.mocap.model.config.rate_hz
        rel = self._split_memo.get(key)
        if rel is None:
            points, captures = self._split_points_of(key[0], key[0] + key[1], key[2])
            indices = [[round(tc * rate) for tc in taken] for taken in captures]
            rel = self._split_memo[key] = (points, indices)
            if len(self._split_memo) > 64:  # a schedule that does not repeat: stop
                self._split_period = None
        shift, m_shift = c * p, c * m_per
        return (
            [q + shift for q in rel[0]],
            [[(i + m_shift) / rate for i in taken] for taken in rel[1]],
        )

    def _split_points_of(self, k: int, k_end: int, m: int) -> tuple[list[int], list[list[float]]]:
        model, rate, every = self.mocap.model, self.rate_hz, self.truth_every
        points, captures = [], []
        while k < k_end:
            tc = model.next_capture_time(k / rate, m)
            k = min(k_end, max(k + 1, math.ceil(tc * rate - 1e-6)), (k // every + 1) * every)
            taken = []
            while (tc := model.next_capture_time(0.0, m)) <= k / rate + 1e-9:  # _captures
                taken.append(tc)
                m = model.index_after(tc)
            points.append(k)
            captures.append(taken)
        return points, captures

    def _step_tick(self, k_end: int) -> None:
        """Lockstep, nothing due inside the tick: the loop's splits in one physics call.

        The world steps to every split point at once and hands back its state at each
        (any split gives bit-identical states); captures, truth records and events then
        follow in the order the split loop of :meth:`_tick` makes them, so the logs and
        the mocap stream are the same. The compiled call and the Python around it are the
        tick's largest single cost after the syscalls: one call instead of one per split."""
        plan = self._next_plan
        if plan is None or plan[0] != self._k or plan[1] != k_end:
            plan = (self._k, k_end, *self._split_points(k_end))
        _, _, points, captures = plan
        events, samples = self.world.step_to(points)
        self._k = k_end
        work = list(zip(points, samples, captures, strict=True))
        # What no output of this tick waits for goes after the tick marker, done while the
        # client computes its answer: the captures (when none of their frames is due at
        # this tick's end) and the truth records. The wire and the log get the same bytes
        # in the same order (truth records stay in order among themselves; with a world
        # event in the tick, whose truth goes between them, nothing is put off).
        first = min((tc for *_, taken in work for tc in taken), default=math.inf)
        if not events and first + self.config.mocap.latency > k_end / self.rate_hz + 1e-9:
            self._after_marker = work  # MocapModel.due's test: t_capture + latency <= t + 1e-9
            return
        e = 0
        for k, sample, taken in work:
            while e < len(events) and round(events[e].t * self.rate_hz) <= k:
                self._world_event(events[e])
                e += 1
            self._record(k, sample, taken)
        for ev in events[e:]:  # none: every event lies at or before k_end, the last point
            self._world_event(ev)

    def _record(self, k: int, sample, taken: list[float]) -> None:
        """Motion capture at the instants ``taken`` and the truth record of substep k."""
        if taken:
            poses = self._poses(sample)
            for tc in taken:
                self.mocap.capture(tc, poses)
        if k % self.truth_every == 0:
            self._log_truth(k / self.rate_hz, sample)

    def _finish_tick(self) -> None:
        """Lockstep, the tick's marker is out: the work put off by _step_tick, and the
        NatNet frames of the next tick packed, while the client computes its answer."""
        work, self._after_marker = self._after_marker, []
        for k, sample, taken in work:
            self._record(k, sample, taken)
        k_next = (self.ticks + 1) * self.substeps_per_tick  # the next tick's end
        if self.config.clock.lockstep_frames_ahead:
            self.mocap.send_ahead(k_next / self.rate_hz)
        else:
            self.mocap.prepare(k_next / self.rate_hz)
        # its split points: they depend on the mocap schedule and the substep count only,
        # and nothing captures until the next tick steps
        self._next_plan = (self._k, k_next, *self._split_points(k_next))

    def _world_event(self, ev) -> None:
        who = "" if ev.vehicle is None else f"vehicle {ev.vehicle + 1}: "
        self._event(ev.t, f"{who}{ev.kind}: {ev.text}")
        if ev.truth:
            self._log_event_truth(ev.t, ev.truth)

    def _captures(self, t: float, sample=None) -> None:
        """Every motion-capture instant up to ``t`` (the substeps end on them), of the
        world now or of ``sample`` (a :class:`sitl.world.WorldSample` at ``t``)."""
        while (tc := self.mocap.next_capture_time(0.0)) <= t + 1e-9:
            self.mocap.capture(tc, self._poses(sample))

    def _truth(self, i: int):
        """Vehicle i's truth now, computed once per substep count."""
        key = (i, self._k)
        if self._truth_cache[0] != key:
            self._truth_cache = (key, self.world.vehicle(i))
        return self._truth_cache[1]

    def _poses(self, sample=None) -> dict[str, tuple]:
        """True poses for motion capture, plain floats (the truth objects are not needed)."""
        if sample is not None:  # the same floats as vehicle_pose() and pole_position_axis()
            bodies = zip(self._vehicle_bodies, sample.x, strict=True)
            poses = {name: (x[0:3], x[6:10]) for name, x in bodies}
            s = sample.s_p
            poses["pole"] = (s[0:3], pole_quaternion(s[6:9]))
            return poses
        world = self.world
        poses = {name: world.vehicle_pose(i) for i, name in enumerate(self._vehicle_bodies)}
        p, n = world.pole_position_axis()
        poses["pole"] = (p, pole_quaternion(n))
        return poses

    def _log_event_truth(self, t: float, messages) -> None:
        """The truth at a release's substep (the exact release state of issue 4's
        criterion), between the grid samples; a grid substep is logged anyway."""
        if self.logger is None or round(t * self.rate_hz) % self.truth_every == 0:
            return
        ns = self._log_ns(t)
        for topic, msg in messages:
            self.logger.write(topic, msg, log_time_ns=ns)

    def _log_truth(self, t: float, sample=None) -> None:
        if self.logger is None:
            return
        ns = self._log_ns(t)
        for topic, msg in self.world.truth_messages(sample):
            self.logger.write(topic, msg, log_time_ns=ns)

    def _incoming(self, t: float) -> None:
        """Handle every message due at ``t`` and put new offboard setpoints into effect."""
        for i, v in enumerate(self.vehicles):
            truth = None
            for ep in v.endpoints:
                if not len(ep.link.up):  # the common case mid-tick: nothing queued
                    continue
                msgs = ep.receive(t)
                if not msgs:
                    continue
                if truth is None:
                    truth = self._truth(i)
                for msg in msgs:
                    v.handle(ep, msg, t, truth)
            if truth is not None:
                self._sync(i)
                if v.new_setpoint and v.ap.mode_name == "OFFBOARD" and v.ap.armed:
                    self._command(i, v.ap.setpoint)
                v.new_setpoint = False
                self._drain_events(v, t)

    def _autopilots(self, t: float) -> None:
        for i, v in enumerate(self.vehicles):
            cmd = v.ap.update(t, self._truth(i))
            self._sync(i)
            self._command(i, cmd)
            v.new_setpoint = False
            self._drain_events(v, t)

    def _command(self, i: int, cmd) -> None:
        """To the world's inner loop, unless it already has this very command."""
        if self._last_command[i] is not cmd:
            self._last_command[i] = cmd
            self.world.command(i, cmd.rates_flu, cmd.thrust)

    def _sync(self, i: int) -> None:
        ap = self.vehicles[i].ap
        if ap.armed != self._world_armed[i]:
            self._world_armed[i] = ap.armed
            self.world.set_armed(i, ap.armed)
        if self._world_held[i] and not ap.held:
            self._world_held[i] = False
            self.world.set_held(i, False)

    def _drain_events(self, v: MavlinkVehicle, t: float) -> None:
        for ev in v.ap.drain_events():
            self._event(ev.t, f"vehicle {v.sysid}: {ev.text}", ev.level)
            v.send_statustext(ev.text, ev.level, t)
        v.announce_state(t)  # clients see a mode or arming change at once, not up to 1 s later

    def _injections(self, t: float) -> None:
        starts = [v.ap.ever_offboard_t for v in self.vehicles if v.ap.ever_offboard_t is not None]
        for action in self.injections.due(t, min(starts) if starts else None):
            self._apply(action, t)
            self._event(t, action.text, "WARNING")

    def _apply(self, a: Action, t: float) -> None:
        i = a.inject.vehicle - 1
        on = a.phase == "start"
        kind = a.inject.kind
        if kind == "link_loss":
            self.vehicles[i].endpoints[0].link.set_outage(on)
        elif kind == "mocap_silence":
            self.mocap.set_silenced(on)
        elif kind == "pole_push":
            self.world.push_pole(a.value)
        elif kind == "mocap_offset":
            self.mocap.set_offset("pole", [a.value if on else 0.0, 0.0, 0.0])
        elif kind == "thrust_loss":
            self.world.set_thrust_scale(i, a.value if on else 1.0)
        elif kind in ("pilot_takeover", "kill", "gcs_hold"):
            ap = self.vehicles[i].ap
            if kind == "kill":
                ap.kill(t)
            elif kind == "gcs_hold":
                ap.request_mode(t, MAIN_AUTO, SUB_AUTO_LOITER, self._truth(i))
            else:  # the pilot holds for DUR s, then lands
                ap.pilot_switch(t, int(a.value) if on else None, self._truth(i))
            self._sync(i)

    # ------------------------------------------------------------------ lockstep waits

    def _sockets(self) -> list:
        return [ep.sock for v in self.vehicles for ep in v.endpoints]

    def _poll_all(self, t: float) -> None:
        for _, ep, _ in self._endpoints:
            ep.poll(t)

    def _heartbeats(self, t: float) -> None:
        """The wall-second HEARTBEAT of a waiting sim: sim time stands still, so it goes
        out past the link faults (a delay in sim time would never elapse)."""
        for v in self.vehicles:
            v.send_heartbeat_now()

    def _wait_first_client(self) -> None:
        t = self.world.t
        self._heartbeats(t)
        self.waiter.note_heartbeat()

        def heard() -> bool:
            return self._stop.is_set() or any(
                ep.heard_valid for v in self.vehicles for ep in v.endpoints
            )

        def serve_natnet() -> None:
            # Before the clock starts a client connects: NatNet first (the flight
            # stack's order), so answer each request as it comes, not every idle period.
            self.mocap.request_period_s, period = 0.0, self.mocap.request_period_s
            try:
                self.mocap.service(t)
            finally:
                self.mocap.request_period_s = period

        idle_period, self.waiter.idle_period_s = self.waiter.idle_period_s, 0.0
        try:
            self.waiter.wait(
                [*self._sockets(), self.mocap.socket],
                poll=lambda: self._poll_all(t),
                done=heard,
                idle=serve_natnet,
                heartbeat=lambda: self._heartbeats(t),
                timeout_s=math.inf,
            )
        finally:
            self.waiter.idle_period_s = idle_period
        self._event(t, "first client message: sim clock starts")

    def _wait_setpoints(self) -> None:
        t = self._k / self.rate_hz
        marker_ms = self._stamp_before_wait
        waiting = {v.sysid for v in self.vehicles if v.endpoints[0].heard_valid}
        answered: set[int] = set()
        endpoints = self._endpoints

        def done() -> bool:
            if self._stop.is_set():
                return True
            for v, ep, offboard in endpoints:
                if ep.setpoint_stamps:  # the raw setpoints' stamps since the last look
                    stamps = ep.take_setpoint_stamps()
                    if offboard and max(stamps) >= marker_ms:
                        answered.add(v.sysid)
            return waiting <= answered

        ok = self.waiter.wait(
            self._socket_list,
            poll=lambda: self._poll_all(t),
            done=done,
            idle=lambda: self.mocap.service(t),
            heartbeat=lambda: self._heartbeats(t),
        )
        if not ok:
            self.stats["lockstep_timeouts"] += 1

    # ------------------------------------------------------------------ logging

    def _write_one_pending(self) -> int:
        logger = self.logger
        return logger.write_pending(limit=1) if logger is not None else 0

    def _log_ns(self, t: float) -> int:
        return to_ns(t) if self.lockstep else unix_ns()

    def _event(self, t: float, text: str, level: str = "INFO") -> None:
        log.info("t=%.3f %s", t, text)
        if self.logger is not None:
            self.logger.event(text, self._log_ns(t), level=level, name="sitl")
