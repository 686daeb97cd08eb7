"""The offboard experiment: one loop, one state machine, from CONNECT to DISARM.

Phases (each transition an ``/events`` entry ``phase <name>``)::

    connect -> arm -> stream (setpoints >= stream_s) -> offboard -> balance
            -> throw -> recover (after the release) -> land -> disarm -> done
    any failure -> abort: land commanded through MAVLink, reason logged

Every tick, on the clock the caller gives (lockstep: the SITL's tick markers;
real time: a drift-free monotonic clock, phase-locked to the mocap frames) and
with the same code in both: drain telemetry and mocap, update the estimator,
compute the phase's command, send exactly one rate + thrust setpoint, forward the
vehicle's mocap pose as ODOMETRY (the link rate-limits it to ~50 Hz), run the
safety monitors of the phase (a violation aborts at once), log.

The release is detected from the estimator (mode ``free``, from mocap and the
known inputs), never from the SITL's truth. The links' blocking commands (arm,
offboard, land, disarm) keep the setpoint stream alive while they wait.
"""

from __future__ import annotations

import collections
import gc
import logging
import math
import select
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

import spinwait
from flightstack.clock import MocapPhaseLock, request_realtime_priority
from flightstack.config import FlightConfigs
from flightstack.control import (
    BalanceController,
    Command,
    ControlState,
    InputLag,
    RecoveryController,
    ThrowController,
    plan_recovery,
    plan_to_2d,
)
from flightstack.control.footprint import fence_problems, throw_origin, throw_sweep
from flightstack.control.recover import Quintic
from flightstack.errors import FlightstackError
from flightstack.messages import ExperimentResult, LoopTiming, RecoveryPlan, ThrowTracking
from flightstack.preflight import StillNoiseMeter, noise_warning
from flightstack.safety import Monitors, Violation
from flightstack.telemetry import TelemetryAttitude, TelemetryStatusText
from planner import frames
from planner.models import G
from runlog import foxglove, to_ns

log = logging.getLogger(__name__)

#: phase names as logged (``phase <name>`` events, ``/setpoint`` ``phase``)
CONNECT, ARM, STREAM, OFFBOARD, BALANCE = "connect", "arm", "stream", "offboard", "balance"
THROW, RECOVER, LAND, DISARM, DONE, ABORT = "throw", "recover", "land", "disarm", "done", "abort"
FLYING = (BALANCE, THROW, RECOVER)
OWN_MODE = (LAND, DISARM, DONE, ABORT)  # the vehicle flies its own mode, not our setpoints

#: exit status of ``flightstack fly`` after an abort
EXIT_ABORT = 3

#: progress lines of WARNING events start so (the commands show them even with --quiet)
WARNING_PREFIX = "warning: "

#: [timing] busy_wait: frames are taken as they arrive until this long before a tick
_BUSY_MARGIN_S = 0.0002


class AbortExperiment(FlightstackError):
    """Raised inside the loop to end in ABORT with a one-line reason.

    ``hands_off``: a pilot (or the kill switch) has the vehicle; the abort commands
    nothing, it logs until the vehicle is down.
    """

    def __init__(self, reason: str, hands_off: bool = False) -> None:
        super().__init__(reason)
        self.hands_off = hands_off


@dataclass
class Outcome:
    """How a run ended."""

    success: bool
    reason: str
    last_phase: str
    t_end: float
    t_throw_start: float | None = None
    t_release: float | None = None
    ticks: int = 0
    compute_ms: list[float] = field(default_factory=list)
    landed: bool = False
    wall_s: float | None = None  # of the flight: connecting to the end (set-up not counted)

    @property
    def exit_code(self) -> int:
        return 0 if self.success else EXIT_ABORT

    def compute_p99(self) -> float | None:
        return float(np.percentile(self.compute_ms, 99)) if self.compute_ms else None


class Experiment:
    """Fly ``plan`` on the vehicle behind ``link`` with ``mocap`` and ``estimator``.

    ``clock.next_tick()`` paces the loop; ``logger`` is a ``runlog.RunLogger`` (or
    None); ``progress(phase, now, text)`` is called at every transition (the CLI
    prints it).
    """

    def __init__(
        self,
        cfgs: FlightConfigs,
        plan: Any,
        link: Any,
        clock: Any,
        mocap: Any,
        estimator: Any,
        logger: Any = None,
        progress: Callable[[str, float, str], None] | None = None,
        unix_offset: float | None = None,
    ) -> None:
        exp = cfgs.experiment
        self.cfgs = cfgs
        self.cfg = exp
        self.vehicle = cfgs.vehicle
        self.pole = cfgs.pole
        self.plan = plan
        self.link = link
        self.clock = clock
        self.mocap = mocap
        self.est = estimator
        self._vehicle_filter = getattr(estimator, "vehicle", None)
        self.logger = logger
        self.progress = progress
        self.stream_s = exp.offboard.stream_s
        self.dt = 1.0 / exp.link.setpoint_rate_hz
        # log time: sim time in lockstep, Unix time in real time
        self.unix_offset = unix_offset
        if abs(plan.L - self.pole.L) > 1e-6:
            raise FlightstackError(
                f"the plan was made for L = {plan.L:g} m but pole.toml has L = {self.pole.L:g} m"
            )
        c = exp.control
        self.balance = BalanceController(self.vehicle, self.pole, c.balance, self.dt, c.model_lag)
        self.throw = ThrowController(
            plan,
            self.vehicle,
            self.pole.L,
            c.throw,
            self.dt,
            self.balance,
            c.model_lag,
            release_lead=None if exp.throw.release_lead_s < 0 else exp.throw.release_lead_s,
            heading=math.radians(exp.throw.heading_deg),
        )
        self.recovery = RecoveryController(self.vehicle, c.recover)
        # Where the throw goes relative to its origin (judged against the geofence at
        # the balance's start); made here, as it takes a few ticks' time.
        b = exp.balance
        self.sweep = throw_sweep(
            plan, self.vehicle, self.pole, exp.recover,
            height=b.ground_clearance_m - float(np.min(self.throw.s_ref[:, 1])),
            heading=self.throw.heading,
        )  # fmt: skip
        self.lag = InputLag(self.vehicle.rate_tau, self.vehicle.thrust_tau)
        self.monitors = Monitors.from_config(exp.safety, self.pole, exp.link.heartbeat_timeout_s)
        self.phase = CONNECT
        self.t_phase = 0.0
        self.now = 0.0
        # Control time: when this tick's setpoint will act on the vehicle. The
        # estimate is predicted to it and the plan read at it (see _update_delay).
        self.t_ctl = 0.0
        self.delay = exp.control.command_delay_s
        self._delay_samples: collections.deque[float] = collections.deque(maxlen=200)
        self._delay_new = False  # samples since the mean was last taken
        self._tracking: tuple | None = None  # the throw tick's record, made after the send
        self.ticks = 0
        self.t_throw: float | None = None
        self.t_release: float | None = None
        self.settled_since: float | None = None
        self._settle: np.ndarray | None = None
        self._t_arrived = 0.0
        self._t_traj = 0.0
        self._descending = False
        self._pending_land = False
        self.balance_target = np.zeros(3)
        self.traj: Quintic | None = None
        self.abort_reason: str | None = None
        self.compute_ms: list[float] = []
        self.estimator_errors = 0
        self._last_frame = None
        est_cfg = self.cfg.estimator
        self.still_noise = StillNoiseMeter((est_cfg.vehicle_body, est_cfg.pole_body))
        self._last_frame_receive: float | None = None
        self._tick_frames: list = []  # ingested since the last tick
        self._ahead_errors: list[str] = []  # estimator errors while waiting for the tick
        self._meanwhile = None  # lockstep: (mocap fd, ingest) while waiting for a marker
        self._frames_to_log: list = []
        self._t_sent = 0.0  # monotonic time this tick's setpoint went out
        self._w_sent = 0.0  # the same on perf_counter
        self.phase_lock = (
            MocapPhaseLock(
                self.dt,
                exp.mocap.phase_lag_s,
                gain=exp.mocap.phase_gain,
                adapt=exp.mocap.phase_lag_adapt,
            )
            if exp.mocap.phase_lock
            else None
        )
        self._battery_unknown_said = False
        self._complaint: tuple[float, str] | None = None  # the vehicle's last warning
        self._clock_steps = 0  # the mocap client's clock-offset steps reported so far
        lockstep = getattr(clock, "lockstep", True)
        self._send_phase = 0.0 if lockstep else self.cfg.timing.send_phase_s
        self.stalls = 0  # real-time ticks that started more than a period late
        self.late_frame_waits = 0  # real-time ticks that waited for their frame
        self.late_frames_caught = 0  # ... and got it within late_frame_wait_s
        self.t0: float | None = None  # first tick (the loop clock's origin)
        self._veh = None
        self._pole = None
        self._state: ControlState | None = None

    # ------------------------------------------------------------------ logging

    def _ns(self, t: float) -> int:
        return to_ns(t + self.unix_offset) if self.unix_offset is not None else to_ns(t)

    def _write(self, topic: str, msg: Any, t: float) -> None:
        if self.logger is not None:
            self.logger.write(topic, msg, self._ns(t))

    def _event(self, text: str, level: str = "INFO") -> None:
        if self.logger is not None:
            self.logger.event(text, self._ns(self.now), level=level, name="flightstack")
        log.debug("t=%.3f %s", self.now, text)  # the run log has it; no console noise
        if level == "WARNING" and self.progress is not None:  # the operator sees these
            self.progress(self.phase, self.now - (self.t0 or 0.0), WARNING_PREFIX + text)

    def _enter(self, phase: str, text: str = "") -> None:
        self.phase = phase
        self.t_phase = self.now
        self._event(f"phase {phase}" + (f": {text}" if text else ""))
        if self.progress is not None:
            self.progress(phase, self.now - (self.t0 or 0.0), text)

    # ------------------------------------------------------------------ run

    def run(self) -> Outcome:
        """Fly the whole experiment; never raises for a flight failure (see Outcome)."""
        # Everything made so far (configs, compiled functions, plan) out of the
        # collector's way: a full collection over it paused the loop for ~60 ms,
        # mid-flight, longer than the mocap-silence monitor allows. The young
        # generations' garbage goes first; a full collection here would cost 15-30 ms
        # of set-up for a little memory.
        gc.collect(1)
        gc.freeze()
        t_wall = time.monotonic()
        try:
            outcome = self._fly()
        finally:
            gc.unfreeze()  # a process that flies again (bench, notebook) collects as usual
        outcome.wall_s = time.monotonic() - t_wall
        return outcome

    def _fly(self) -> Outcome:
        try:
            self._connect()
            while self.phase != DONE:
                self._tick()
            return self._finish(True, "throw flown, vehicle landed and disarmed")
        except AbortExperiment as exc:
            return self._abort(str(exc), exc.hands_off)
        except FlightstackError as exc:  # the link or mocap gave up mid-flight
            return self._abort(f"{self.phase}: {exc}")
        except KeyboardInterrupt:
            # Ctrl-C mid-flight means "stop": land it (a second Ctrl-C ends the landing).
            return self._abort("interrupted by the user")

    def _connect(self) -> None:
        self.now = self.t_ctl = self.t0 = self.clock.now()
        self._enter(CONNECT, getattr(self.link, "url", ""))
        mismatch = self.plan.inner_loop_mismatch(self.vehicle)
        if mismatch is not None:  # flyable maybe, but not what the tracking expects
            self._event(mismatch, "WARNING")
        prio = self.cfg.timing.realtime_priority
        if prio > 0 and not getattr(self.clock, "lockstep", True):
            if request_realtime_priority(prio):
                self._event(f"control loop thread at SCHED_FIFO priority {prio}")
            else:
                self._event(
                    f"[timing] realtime_priority = {prio} not granted (needs root or "
                    "CAP_SYS_NICE): normal scheduling",
                    "WARNING",
                )
        write_pending = getattr(self.logger, "write_pending", None)
        if write_pending is not None and hasattr(self.link, "idle_work"):
            # lockstep: the log is encoded while the link polls for the SITL's next tick
            self.link.idle_work = lambda: write_pending(1)
        try:
            self.mocap.connect()
            self.link.connect()
        except FlightstackError as exc:
            raise AbortExperiment(f"connect: {exc}") from None
        if getattr(self.clock, "lockstep", False) and getattr(self.mocap, "lockstep", False):
            # The SITL sends a tick's frames once it knows them (mocap latency >= a
            # tick: right after the marker before): the loop decodes them and takes
            # them into the estimator while it waits for that tick's marker, when its
            # work for this tick (setpoint, monitors, log) is done -- the same updates in
            # the same order as at the tick, off the path to its setpoint.
            self._meanwhile = (self.mocap.fileno(), self._ingest_ahead)

    def _wait_for_tick(self) -> None:
        """Real time: take mocap frames (and telemetry) as they arrive until the tick.

        Their receive time (and so the capture time the estimator works with)
        is then the arrival, not the next tick; at 5 m/s a frame left waiting
        half a tick would look 2.5 cm off. Each frame goes into the estimator on
        arrival, so the tick after it starts with the estimate (frame to setpoint:
        the tick's own work only). Lockstep needs none of this: frames are due by
        the tick's marker.
        """
        clock = self.clock
        if getattr(clock, "lockstep", True) or clock.t0 is None:
            return
        fileno = getattr(self.mocap, "fileno", None)
        if fileno is None:
            return
        deadline = clock.t0 + (clock.ticks + clock.overruns) * clock.period
        # the clock's own wait covers what is left: its final spin (spin_s, or with
        # [timing] busy_wait the last 0.2 ms), taking the frames that come meanwhile
        # (_arrival_work); select's wake-up may overshoot into it, not past it
        margin = _BUSY_MARGIN_S if self.cfg.timing.polls() else clock.spin_s
        self._take_frames_until(fileno(), deadline - margin, first_only=False)

    def _arrival_work(self) -> tuple[int, Callable[[], None]] | None:
        """Real time: (mocap fd, take its frames into the estimator) for the clock's
        final spin, as ``_wait_for_tick`` takes them before it."""
        if self.clock.t0 is None:
            return None
        fileno = getattr(self.mocap, "fileno", None)
        if fileno is None:
            return None
        return (fileno(), lambda: self._ingest(self.mocap.poll()))

    def _take_frames_until(self, fd: int, limit: float, first_only: bool) -> bool:
        """Until monotonic ``limit`` (or the first frame), ingest mocap frames as they
        arrive, and telemetry between them; True if a frame came."""
        got = False
        busy = self.cfg.timing.polls()
        write_pending = getattr(self.logger, "write_pending", None)
        work = (lambda: write_pending(1)) if busy and write_pending is not None else None
        link_fileno = getattr(self.link, "fileno", None)
        fds = [fd] if link_fileno is None else [fd, link_fileno()]
        while (remaining := limit - time.monotonic()) > 0.0:
            if busy:  # [timing] busy_wait: poll, the run log written meanwhile
                ready = fds if spinwait.poll(fds, limit, work) else []
            else:
                ready = select.select(fds, [], [], remaining)[0]
            if not ready:
                continue
            frames_in = self.mocap.poll()
            if frames_in:
                self._ingest(frames_in)
                got = True
                if first_only:
                    break
            if link_fileno is not None:
                self._take_records(self.link.poll(), None)
        return got

    def _wait_for_late_frame(self) -> None:
        """Real time, phase-locked: wait a little for the frame this tick was put after.

        Frames arrive with some jitter; one that comes just after the tick's start
        would leave this setpoint on a frame a whole frame period old. Up to
        ``[mocap] late_frame_wait_s`` of waiting for it bounds what this adds to the
        setpoint period; a dropped frame costs that wait once.
        """
        lock, clock = self.phase_lock, self.clock
        wait = self.cfg.mocap.late_frame_wait_s
        if wait <= 0.0 or lock is None or getattr(clock, "lockstep", True):
            return
        fileno = getattr(self.mocap, "fileno", None)
        deadline = clock.last_deadline
        if fileno is None or deadline is None or clock.last_late > wait:
            return
        if not lock.frame_missing(deadline, self._last_frame_receive):
            return
        self.late_frame_waits += 1
        if self._take_frames_until(fileno(), deadline + wait, first_only=True):
            self.late_frames_caught += 1
        self.now = clock.now()

    def _tick(self) -> None:
        # Lockstep: what the last tick made and kept (run-log records queued for the
        # writer, the estimator's history) out of the collector's reach as well: the
        # young generations would otherwise hold thousands of queued records, and a
        # collection of them paused a tick for 1-5 ms. freeze() only moves list heads; a
        # flight makes no reference cycles (measured: none over a demo flight), and
        # run() unfreezes at its end. Not in real time: there the p99 frame-to-setpoint
        # latency came out worse with it (2.3-4.1 ms against 2.0 ms, paired runs).
        if getattr(self.clock, "lockstep", False):
            gc.freeze()
        try:
            self._wait_for_tick()
            meanwhile = self._meanwhile
            if meanwhile and self.link.next_tick_time() is None:
                meanwhile = None  # the first ticks: the markers' spacing not known yet
            if meanwhile:  # those that came during this tick first, then as they come
                self._ingest_ahead()
            elif not getattr(self.clock, "lockstep", True):
                meanwhile = self._arrival_work()  # real time: frames in the final spin
            self.now = self.clock.next_tick(meanwhile) if meanwhile else self.clock.next_tick()
            self._wait_for_late_frame()
        except FlightstackError as exc:
            raise AbortExperiment(f"clock: {exc}") from None
        w0 = time.perf_counter()
        self.ticks += 1
        frames_n = self._receive()
        self._real_time_schedule()
        s = self._state
        cmd = self._step(s)
        # The setpoint goes out first, then the monitors judge this tick (the
        # setpoint of a violating tick goes out too: lockstep needs one per marker,
        # and the abort follows at once). In lockstep the SITL steps while the
        # rest of the tick -- monitors, input records -- runs here.
        self._send(cmd)
        violation = self._check_safety(s, cmd)
        self._log_inputs()
        if violation is not None:
            raise AbortExperiment(str(violation), violation.hands_off)
        self._after_send(w0, frames_n)
        self._blocking_actions()

    def _real_time_schedule(self) -> None:
        """Real time: note a stalled start, and keep ticks in phase with the mocap.

        A tick that starts more than a period late means this process (or, with
        the SITL on the same machine, the whole host) did not run: the mocap
        cannot be judged silent over a time the loop was not looking, so the
        silence monitor's window restarts here. Frames that did arrive meanwhile
        were in the socket and already count.
        """
        clock = self.clock
        if getattr(clock, "lockstep", True) or not hasattr(clock, "last_late"):
            return
        late = clock.last_late
        if late > self.dt:
            self.stalls += 1
            self.monitors.mocap.resume(self.now)
            self._event(
                f"loop started {late * 1000:.0f} ms late (this process or its host stalled)",
                "WARNING",
            )
        if self.phase_lock is not None and self._last_frame_receive is not None:
            deadline = clock.last_deadline
            if deadline is not None:
                clock.shift(self.phase_lock.correction(deadline, self._last_frame_receive, late))

    # ------------------------------------------------------------------ receive

    def _receive(self) -> int:
        """This tick's telemetry and mocap frames (those that arrived during the
        real-time wait are in already); the estimate for the control time."""
        self._take_records(self.link.poll(), self.now)
        for text in self._ahead_errors:  # at this tick, as if its frames came with it
            self._event(text, "WARNING")
        self._ahead_errors = []
        self._ingest(self.mocap.poll())
        frames_in, self._tick_frames = self._tick_frames, []
        self._frames_to_log = frames_in
        for ev in self.est.pop_events():
            self._event(f"estimator: {ev.message}", ev.level)
        self._update_delay()
        self.t_ctl = self.now + self.delay
        try:
            veh, pole = self.est.estimate(self.t_ctl)
        except (ValueError, ArithmeticError, np.linalg.LinAlgError) as exc:
            self.estimator_errors += 1
            if self.estimator_errors == 1:
                self._event(f"estimator error: {exc}", "WARNING")
            veh = pole = None
        self._veh, self._pole = veh, pole
        self._state = self._control_state(veh, pole)
        return len(frames_in)

    def _take_records(self, records: list, stamp: float | None) -> None:
        """Telemetry records to the log (at ``stamp``, else their arrival) and the
        delay samples."""
        for rec in records:
            topic = getattr(rec, "TOPIC", None)
            if topic:
                self._write(topic, rec, rec.t if stamp is None else stamp)
            if isinstance(rec, TelemetryStatusText):
                self._vehicle_says(rec)
            elif isinstance(rec, TelemetryAttitude):
                # rec.t: the tick it arrived at (a blocking command may have run ticks)
                delay = rec.t - rec.time_boot_ms / 1000.0
                if 0.0 <= delay <= self.cfg.control.max_delay_s:
                    self._delay_samples.append(delay)
                    self._delay_new = True

    def _vehicle_says(self, rec: TelemetryStatusText) -> None:
        """The vehicle's STATUSTEXT into the events (warnings reach the operator); its
        last complaint explains a refused command."""
        level = "ERROR" if rec.severity <= 3 else "WARNING" if rec.severity == 4 else "INFO"
        self._event(f"vehicle: {rec.text}", level)
        if rec.severity <= 4:
            self._complaint = (self.now, rec.text)

    def _refused(self, what: str, res) -> AbortExperiment:
        """The abort of a refused command, with what the vehicle said about it (PX4
        explains a denied arm or mode switch in a STATUSTEXT next to the ACK)."""
        self._take_records(self.link.poll(), None)
        said = ""
        if self._complaint is not None and self.now - self._complaint[0] <= 3.0:
            said = f" (the vehicle: {self._complaint[1]!r})"
        return AbortExperiment(f"{what}: {res}{said}")

    def _ingest_ahead(self) -> None:
        """Lockstep, waiting for the next marker: the frames due at it, sent ahead."""
        self._ingest(self.mocap.poll(ahead=self.link.next_tick_time()), ahead=True)

    def _ingest(self, frames_in: list, ahead: bool = False) -> None:
        """Mocap frames into the estimator and the monitors (kept for the tick)."""
        if not frames_in:
            return
        est, monitor, lock = self.est, self.monitors.mocap, self.phase_lock
        still = self.phase in (ARM, STREAM)  # the vehicle stands still: the mocap's noise
        real_time = lock is not None and not getattr(self.clock, "lockstep", True)
        for f in frames_in:
            try:
                est.update_mocap(f)
            except (ValueError, ArithmeticError, np.linalg.LinAlgError) as exc:
                # A numerical failure inside the estimator must not take the loop
                # down (an abort still has to land the vehicle); it counts as
                # divergence while flying.
                self.estimator_errors += 1
                if self.estimator_errors == 1:
                    if ahead:
                        self._ahead_errors.append(f"estimator error: {exc}")
                    else:
                        self._event(f"estimator error: {exc}", "WARNING")
            monitor.frame(f.t_receive)
            if lock is not None:
                # real time: when the frame is in the estimate (its arrival and this
                # update): the adapted lag covers both, the tick starts once it is in
                lock.frame(f.frame_number, f.t_capture, time.monotonic() if real_time else None)
            if still:
                self.still_noise.frame(f)
        self._tick_frames.extend(frames_in)
        self._last_frame = frames_in[-1]
        self._last_frame_receive = frames_in[-1].t_receive

    def _log_inputs(self) -> None:
        """This tick's mocap frames, estimates and throw tracking to the log (after the
        setpoint)."""
        if self._tracking is not None:
            self._log_tracking()
        for f in self._frames_to_log:
            for topic, msg in f.log_records():
                self._write(topic, msg, f.t_receive)
        self._frames_to_log = []
        steps = getattr(self.mocap, "clock_steps", None)
        if steps is not None and steps[0] != self._clock_steps:
            self._clock_steps = steps[0]
            self._event(
                f"mocap: capture times moved by {steps[1] * 1000:+.1f} ms at once (the clock "
                f"offset to the server re-estimated; {steps[0]} so far): at speed the "
                "estimates' frames are that far off in time",
                "WARNING",
            )
        if self._state is not None:
            veh, pole = self._veh, self._pole
            vf = self._vehicle_filter  # its gate, for reading a rejection offline
            gate = () if vf is None else (vf.nis, vf.frames_rejected)
            self._write("/estimate/vehicle", veh.message(*gate), self.now)
            if getattr(pole, "valid", False):
                self._write("/estimate/pole", pole.message(), self.now)
            if self.ticks % 4 == 0:
                self._log_scene(veh, pole)

    def _update_delay(self) -> None:
        """The uplink delay the loop compensates: configured, or measured in lockstep.

        In lockstep every telemetry stamp is sim time and a delayed message is
        delivered with the first tick marker after its due time, so now -
        time_boot_ms is the downlink delay rounded up to a tick; the mean of
        those, less half a tick, estimates the mean delay (unbiased for a
        delay spread over the tick, as jitter makes it). The link's faults are
        configured per direction; the downlink's stands in for the uplink's.
        """
        c = self.cfg.control
        if not (c.measure_delay and getattr(self.clock, "lockstep", False)):
            return
        if self._delay_new:  # the mean of 200 samples only when one came in
            self._delay_new = False
            samples = self._delay_samples
            mean = math.fsum(samples) / len(samples)  # np.mean of a deque: ~15 us
            measured = max(0.0, mean - 0.5 * self.dt) if mean > 1e-6 else 0.0
            self.delay = min(max(c.command_delay_s, measured), c.max_delay_s)

    def _control_state(self, veh, pole) -> ControlState | None:
        if veh is None or not getattr(veh, "valid", False):
            return None
        R = frames.quat_to_rotmat(veh.q)
        s = ControlState(self.t_ctl, np.asarray(veh.p, float), np.asarray(veh.v, float), R)
        if getattr(pole, "valid", False) and pole.mode == "attached" and pole.ab is not None:
            s.a, s.b, s.a_dot, s.b_dot = (float(x) for x in pole.ab)
            s.pole_attached = True
        else:
            s.pole_attached = self.t_release is None and self.phase not in (RECOVER, LAND)
        return s

    def _log_scene(self, veh, pole) -> None:
        ns = self._ns(self.now)
        self._write("/tf", foxglove.frame_transform(ns, "vehicle", veh.p, veh.q), self.now)
        if getattr(pole, "valid", False):
            scene = foxglove.vehicle_pole_scene(
                ns, veh.p, veh.q, pole.p, pole.n, 2 * self.pole.L, attached=pole.mode == "attached"
            )
        else:
            scene = foxglove.vehicle_pole_scene(ns, veh.p, veh.q)
        self._write("/scene", scene, self.now)

    # ------------------------------------------------------------------ phases

    def _hover_command(self, s: ControlState | None) -> Command:
        if s is None:
            return Command(G, np.zeros(3))
        return self.balance.compute(s, self.lag.a_q, self.lag.omega)

    def _step(self, s: ControlState | None) -> Command:
        self.lag.advance(self.t_ctl)
        if self.phase == CONNECT:
            self._enter(ARM)
            return self._hover_command(s)
        if self.phase in (ARM, STREAM, OFFBOARD):
            if s is not None and self.phase != ARM:
                self.balance.set_reference(s.p, s.yaw)
            return self._hover_command(s)
        if self.phase == BALANCE:
            return self._step_balance(s)
        if self.phase == THROW:
            return self._step_throw(s)
        if self.phase == RECOVER:
            return self._step_recover(s)
        # land, disarm: the vehicle flies its own mode; keep the stream (lockstep)
        return self._hover_command(s)

    def _require_state(self, s: ControlState | None) -> ControlState:
        if s is None:
            raise AbortExperiment(f"{self.phase}: no valid vehicle estimate")
        return s

    def _begin_balance(self) -> None:
        s = self._state
        if s is None:
            raise AbortExperiment("balance: no valid vehicle estimate at OFFBOARD")
        b = self.cfg.balance
        # The plan dips below its start (it swings the pole up); start high enough.
        target = throw_origin(s.p, float(np.min(self.throw.s_ref[:, 1])), b)
        self.balance_target = target
        self._t_arrived = self.now
        self.balance.set_reference(s.p, s.yaw)
        self._enter(
            BALANCE,
            f"hover with the pole until settled at ({target[0]:.2f}, {target[1]:.2f}, "
            f"{target[2]:.2f}) m",
        )
        # in BALANCE already: an abort lands the vehicle we now fly
        self._check_room(target)

    def _check_room(self, origin: np.ndarray) -> None:
        """The throw from ``origin`` (its vehicle path, recovery included) must stay in
        the geofence, or the monitor would abort it with the pole in the air: abort now,
        saying by how much. A pole flying out of the fence is a warning."""
        safety = self.cfg.safety
        if not safety.fence_precheck:
            return
        fp = self.sweep.footprint(origin, self.cfg.balance.ground_z)
        vehicle, pole = fence_problems(fp, safety.fence_min, safety.fence_max)
        where = f"the throw from ({origin[0]:.2f}, {origin[1]:.2f}, {origin[2]:.2f}) m"
        for line in pole:
            self._event(f"{where}: {line}", "WARNING")
        if vehicle:
            problems = "; ".join(vehicle)
            raise AbortExperiment(f"balance: {where} does not fit the geofence: {problems}")

    def _move_reference(self) -> bool:
        """Move the hover reference toward the balance target and turn its heading to
        the throw's; True once both are there."""
        b = self.cfg.balance
        heading = self.throw.heading  # [throw] heading_deg: the plan's x axis
        turn = math.remainder(heading - self.balance.yaw_ref, 2.0 * math.pi)
        yaw_step = b.yaw_rate * self.dt
        turned = abs(turn) <= yaw_step
        yaw = heading if turned else self.balance.yaw_ref + math.copysign(yaw_step, turn)
        d = self.balance_target - self.balance.p_ref
        dist = float(np.linalg.norm(d))
        step = b.climb_speed * self.dt
        if dist <= step:
            self.balance.set_reference(self.balance_target, yaw)
            return turned
        v = d / dist * b.climb_speed
        self.balance.set_reference(self.balance.p_ref + v * self.dt, yaw, v)
        return False

    def _step_balance(self, s: ControlState | None) -> Command:
        s = self._require_state(s)
        b = self.cfg.balance
        if not self._move_reference():
            self.settled_since = None
            self._settle = None
            self._t_arrived = self.now
            return self.balance.compute(s, self.lag.a_q, self.lag.omega)
        # The settle criteria judge low-passed values: single mocap frames carry
        # ~0.5 deg of axis noise, about the pole tilt tolerance itself.
        raw = np.array(
            [
                np.linalg.norm(s.p - self.balance.p_ref),
                np.linalg.norm(s.v),
                math.hypot(s.a, s.b) / self.pole.L,
                math.hypot(s.a_dot, s.b_dot) / self.pole.L,
                abs(math.remainder(s.yaw - self.throw.heading, 2.0 * math.pi)),
            ]
        )
        k = min(1.0, self.dt / b.filter_s) if b.filter_s > 0 else 1.0
        self._settle = raw if self._settle is None else self._settle + k * (raw - self._settle)
        tol = np.array([b.pos_tol_m, b.vel_tol, b.pole_tilt_tol, b.pole_rate_tol, b.yaw_tol])
        settled = s.pole_attached and bool(np.all(self._settle <= tol))
        if not settled:
            self.settled_since = None
        elif self.settled_since is None:
            self.settled_since = self.now
        elapsed = self.now - self._t_arrived
        if (
            self.settled_since is not None
            and self.now - self.settled_since >= b.settle_time_s
            and elapsed >= b.min_time_s
        ):
            self._start_throw(s)
            return self._step_throw(s)
        if elapsed > b.timeout_s:
            f = self._settle
            raise AbortExperiment(
                f"balance: not settled within {b.timeout_s:g} s (position error {f[0]:.3f} m, "
                f"speed {f[1]:.3f} m/s, pole tilt {f[2]:.3f} rad, tilt rate {f[3]:.3f} rad/s, "
                f"heading {f[4]:.3f} rad)"
            )
        return self.balance.compute(s, self.lag.a_q, self.lag.omega)

    def _start_throw(self, s: ControlState) -> None:
        self._check_battery("throw")
        self.throw.start(s)
        self.t_throw = self.t_ctl
        self.monitors.saturation.reset()
        p = s.p
        self._enter(THROW, f"from ({p[0]:.2f}, {p[1]:.2f}, {p[2]:.2f}) m, T = {self.plan.T:g} s")

    def _step_throw(self, s: ControlState | None) -> Command:
        s = self._require_state(s)
        t_rel = self.t_ctl - self.t_throw
        T = self.plan.T
        tc = self.cfg.throw
        if self._pole is not None and getattr(self._pole, "valid", False):
            if self._pole.mode == "free" and t_rel >= T - tc.release_earliest_s:
                return self._release(s, t_rel)
        if t_rel > T + tc.release_window_s:
            raise AbortExperiment(
                f"throw: no release within {tc.release_window_s:g} s after T = {T:g} s"
            )
        cmd = self.throw.compute(t_rel, s, self.lag.a_q, self.lag.omega)
        # its /throw/tracking record is made after the setpoint is out (_log_tracking)
        self._tracking = (self.now, t_rel, s, cmd.a_q, float(cmd.omega[1]))
        return cmd

    def _log_tracking(self) -> None:
        """The throw tick's plan, flown 2D state and inputs on /throw/tracking."""
        now, t_rel, s, a_q, omega_y = self._tracking
        self._tracking = None
        k = self.throw.index(t_rel)
        ref = self.throw.reference(t_rel)
        if s.pole_attached:
            flown = plan_to_2d(s, self.throw.origin, self.pole.L, self.throw.heading)
        else:
            flown = ref * np.nan
        self._write(
            ThrowTracking.TOPIC,
            ThrowTracking(
                t=now,
                t_rel=t_rel,
                plan=ref.tolist(),
                flown=flown.tolist(),
                u_ff=self.throw.u_cmd_ref[min(k, self.throw.N)].tolist(),
                u=[a_q, omega_y],
            ),
            now,
        )

    def _release(self, s: ControlState, t_rel: float) -> Command:
        self.t_release = self.now
        self._event(f"release detected {t_rel:.3f} s into the throw (plan T = {self.plan.T:g} s)")
        veh, pole = self._veh, self._pole
        acc = np.asarray(getattr(veh, "acc", np.zeros(3)), dtype=float)
        s_p = np.asarray(pole.s_p, dtype=float) if np.all(np.isfinite(pole.s_p)) else None
        traj, clearance = plan_recovery(
            s.p, s.v, acc, s_p, self.cfg.recover, self.pole, self.throw.heading
        )
        self.traj = traj
        self.recovery.yaw_ref = self.throw.yaw_ref
        self._write(
            RecoveryPlan.TOPIC,
            RecoveryPlan(
                t=self.now,
                start=s.p.tolist(),
                target=traj.p1.tolist(),
                duration=traj.T,
                clearance=clearance if math.isfinite(clearance) else None,
            ),
            self.now,
        )
        if clearance < self.cfg.recover.clearance_m:
            self._event(
                f"recovery: best path keeps only {clearance:.2f} m from the predicted pole",
                "WARNING",
            )
        self.monitors.saturation.reset()
        self._t_traj = self.t_ctl
        self._descending = False
        self._enter(RECOVER, f"to ({traj.p1[0]:.2f}, {traj.p1[1]:.2f}, {traj.p1[2]:.2f}) m")
        return self._step_recover(s)

    def _step_recover(self, s: ControlState | None) -> Command:
        s = self._require_state(s)
        s.pole_attached = False
        rc = self.cfg.recover
        t = self.t_ctl - self._t_traj
        if self._descending is False and t >= self.traj.T + rc.hover_s:
            # Clear of the pole and at rest: come down quickly under our own
            # control; AUTO.LAND's slow descent then covers only the last metre.
            p0 = self.traj.p1
            p1 = np.array([p0[0], p0[1], self.cfg.balance.ground_z + rc.descend_to_m])
            T = max(1.0, abs(p0[2] - p1[2]) / rc.descent_speed)
            if p0[2] > p1[2]:
                self.traj = Quintic.fit(p0, np.zeros(3), np.zeros(3), p1, T)
                self._event(f"recovery: descend to {p1[2]:.2f} m in {T:.1f} s")
            self._t_traj, t = self.t_ctl, 0.0
            self._descending = True
        elif self._descending and t >= self.traj.T + rc.hover_s:
            self._pending_land = True
        p_ref, v_ref, a_ref = self.traj.at(t)
        return self.recovery.compute(s, p_ref, v_ref, a_ref)

    # ------------------------------------------------------------------ safety

    def _check_safety(self, s: ControlState | None, cmd: Command) -> Violation | None:
        m = self.monitors
        now = self.now
        if self.phase not in (STREAM, OFFBOARD, *FLYING):
            return None
        st = self.link.state
        telemetry_age = now - max(st.attitude_time, st.position_time)
        v = m.link.check(now, self.link.heartbeat_age(now), telemetry_age)
        if v is None and self.phase in FLYING:
            v = m.mode.check(now, st.flight_mode, st.armed, st.last_heartbeat_time)
        if v is None:
            v = m.mocap.check(now)
        if v is not None or self.phase not in FLYING or s is None:
            return v
        v = (
            m.geofence.check(now, s.p)
            or m.tilt.check(now, s.R)
            or m.saturation.check(now, cmd.saturated)
        )
        if v is not None:
            return v
        pole_expected = self.phase == BALANCE or (
            self.phase == THROW
            and self.t_ctl - self.t_throw < self.plan.T - self.cfg.throw.release_earliest_s
        )
        if pole_expected:
            # before the estimator's verdict: a lost pole is why it would diverge
            v = self._check_pole(now)
            if v is not None:
                return v
        if self.estimator_errors:
            return Violation(m.estimator.name, now, "the estimator failed on a mocap frame")
        if m.divergence_checks:
            div = self.est.diverged
            if self.phase == RECOVER and "pole" in getattr(div, "reason", ""):
                div = None  # the free pole's estimate no longer steers the vehicle
            return m.estimator.check(now, div)
        return None

    def _check_pole(self, now: float) -> Violation | None:
        """Pole lost? From this tick's mocap frames, and the estimator's mode."""
        pole = self._pole
        mode = pole.mode if pole is not None and getattr(pole, "valid", False) else None
        monitor, est = self.monitors.pole, self.cfg.estimator
        for frame in self._frames_to_log:
            pb = frame.bodies.get(est.pole_body)
            vb = frame.bodies.get(est.vehicle_body)
            if pb is None or vb is None or not (pb.tracking_valid and vb.tracking_valid):
                continue
            monitor.frame(frame.t_capture, frames.quat_axis_z(pb.q), pb.p, vb.p)
        return monitor.check(now, mode)

    # ------------------------------------------------------------------ send

    def _send(self, cmd: Command) -> None:
        # Keep the rate loop linear: a step larger than ang_accel_max * rate_tau
        # would meet the vehicle's angular-acceleration limit, a lag the models
        # (ours and the estimator's) do not have.
        v = self.vehicle
        if v.rate_tau > 0:
            step = v.ang_accel_max * v.rate_tau
            # np.clip's values, in floats (np.clip of three numbers: ~10 us a tick)
            lag_w = self.lag.omega.tolist()
            w = np.asarray(cmd.omega, dtype=float).tolist()
            pairs = zip(w, lag_w, strict=True)
            cmd.omega = np.array([min(max(c, o - step), o + step) for c, o in pairs])
        k = self._thrust_scale()
        if self._send_phase > 0.0:  # real time: at a fixed phase of the tick
            self.clock.hold_until(self._send_phase)
        sp = self.link.send_rates_thrust(self.now, cmd.omega, cmd.a_q / k)
        self._t_sent = time.monotonic()
        self._w_sent = time.perf_counter()
        sp.phase = self.phase
        sp.saturated = bool(sp.saturated or cmd.saturated)
        sp.a_q, sp.thrust_scale = cmd.a_q, k
        self._write("/setpoint", sp, self.now)
        a_sent = float(sp.a_q_sent)
        w_sent = np.asarray(sp.omega_sent, dtype=float)
        # stamped with the time they act on the vehicle (see _update_delay); the
        # estimator models the thrust that went out, the controllers' lag the one the
        # vehicle makes of it
        if self.phase in OWN_MODE:  # AUTO.LAND flies: the stream only keeps the link up
            self.est.release_inputs(self.t_ctl)
        else:
            self.est.set_inputs(self.t_ctl, a_sent, w_sent)
        self.lag.command(self.t_ctl, Command(a_sent * k, w_sent))
        veh = self._veh
        if veh is not None and getattr(veh, "valid", False):
            self.link.send_odometry(self.now, veh.p, veh.q, veh.v)

    def _report_still_noise(self) -> None:
        """The mocap's noise while the vehicle stood still, against the estimator's."""
        noise = self.still_noise.noise()
        if noise is None:
            return
        est = self.cfg.estimator
        self._event(
            f"mocap noise while still: {noise.pos * 1000:.2f} mm, "
            f"{math.degrees(noise.ang):.2f} deg per axis ({noise.frames} frames)"
        )
        warning = noise_warning(noise, est.noise_pos, est.noise_ang)
        if warning is not None:
            self._event(warning, "WARNING")

    def _thrust_scale(self) -> float:
        """The vehicle estimate's thrust scale k while the loop flies the vehicle (1 in
        the other phases: held at the start, k cannot be observed; landing, the
        autopilot flies). The vehicle makes k times the configured thrust curve's
        acceleration, so a request divided by k comes out as asked."""
        if not self.cfg.control.thrust_scale or self.phase not in (BALANCE, THROW, RECOVER):
            return 1.0
        veh = self._veh
        if veh is None or not getattr(veh, "valid", False):
            return 1.0
        k = float(getattr(veh, "thrust_scale", 1.0))
        return k if math.isfinite(k) and k > 0.0 else 1.0

    def _after_send(self, w0: float, frames_n: int) -> None:
        ms = (self._w_sent - w0) * 1000.0  # tick start to setpoint sent
        self.compute_ms.append(ms)
        latency = None
        if not getattr(self.clock, "lockstep", True) and frames_n and self._last_frame_receive:
            # real time: the loop clock is time.monotonic, as the frames' receive times;
            # to the setpoint's send, not to the end of the tick's bookkeeping
            latency = (self._t_sent - self._last_frame_receive) * 1000.0
        self._write(
            LoopTiming.TOPIC,
            LoopTiming(
                t=self.now,
                tick=self.ticks,
                compute_ms=ms,
                frames=frames_n,
                frame_to_setpoint_ms=latency,
                phase=self.phase,
                delay_ms=self.delay * 1000.0,
            ),
            self.now,
        )

    # ------------------------------------------------------------------ commands

    def _blocking_actions(self) -> None:
        """Transitions that need a command to the vehicle (after this tick's setpoint)."""
        link = self.link
        if self.phase == ARM:
            res = link.arm()
            if not res.ok:
                raise self._refused("arm", res)
            self._enter(STREAM, f"setpoints for {self.stream_s:g} s before OFFBOARD")
        elif self.phase == STREAM and self.now - self.t_phase >= self.stream_s:
            self._report_still_noise()
            self._check_battery("offboard")
            if self.link.state.rc_ok is False:
                self._event(
                    "no safety pilot RC (SYS_STATUS: no RC receiver with a transmitter): "
                    "nobody can take the vehicle over by a switch",
                    "WARNING",
                )
            self._enter(OFFBOARD)
            res = link.set_offboard()
            if not res.ok:
                raise self._refused("offboard", res)
            self.monitors.mode.expect(self.now, "OFFBOARD")
            self.lag.reset()
            self._begin_balance()
        elif self.phase == RECOVER and self._pending_land:
            self._pending_land = False
            self._enter(LAND)
            res = link.land()
            if not res.ok:
                raise self._refused("land", res)
            self.monitors.mode.expect(self.now, "AUTO.LAND")
        elif self.phase == LAND:
            self._check_landing_mode()
            if self._landed():
                self._enter(DISARM)
            elif self.now - self.t_phase > self.cfg.recover.land_timeout_s:
                raise AbortExperiment(
                    f"land: not on the ground within {self.cfg.recover.land_timeout_s:g} s"
                )
        elif self.phase == DISARM:
            if link.state.armed:
                res = link.disarm()
                if not res.ok:
                    raise self._refused("disarm", res)
            self._enter(DONE)

    def _check_landing_mode(self) -> None:
        """LAND: a pilot may take the landing over (the throw is done: wait for the
        touchdown); any other mode than AUTO.LAND (a hold) lands again, as an abort."""
        st, m = self.link.state, self.monitors.mode
        if m.expected != "AUTO.LAND":
            return  # the pilot's already
        v = m.check(self.now, st.flight_mode, st.armed, st.last_heartbeat_time)
        if v is None or not st.armed:
            return  # a disarm: landed (or killed), _landed() says
        if not v.hands_off:
            raise AbortExperiment(str(v))
        m.stop()
        self._event(f"land: {st.flight_mode}: the pilot lands it; waiting for the touchdown")

    def _check_battery(self, phase: str) -> None:
        """Enough charge to go on (``[safety] battery_min_pct``)? A battery the vehicle
        does not report is said once, not judged."""
        least = self.cfg.safety.battery_min_pct
        if least <= 0.0:
            return
        st = self.link.state
        if st.battery_pct is None:
            if not self._battery_unknown_said:
                self._battery_unknown_said = True
                self._event("battery: not reported (SYS_STATUS): not checked", "WARNING")
            return
        volts = "" if st.battery_v is None else f", {st.battery_v:.1f} V"
        if st.battery_pct < least:
            raise AbortExperiment(
                f"{phase}: battery {st.battery_pct} %{volts} is below [safety] "
                f"battery_min_pct = {least:g} %"
            )
        self._event(f"battery {st.battery_pct} %{volts} before {phase}")

    def _landed(self) -> bool:
        st = self.link.state
        return (not st.armed) or st.landed_state == "ON_GROUND"

    # ------------------------------------------------------------------ end

    def _abort(self, reason: str, hands_off: bool = False) -> Outcome:
        self.abort_reason = reason
        self._log_inputs()  # the aborted tick's frames and estimates
        self._event(f"abort: {reason}", "ERROR")
        was = self.phase
        self._enter(ABORT, reason)
        landed = False
        if hands_off:
            landed = self._hands_off()
        elif was in (ARM, STREAM, OFFBOARD):
            landed = self._stand_down()
        elif was != CONNECT:
            landed = self._land_after_abort()
        out = self._finish(False, reason, was)
        out.landed = landed
        return out

    def _stand_down(self) -> bool:
        """Abort before OFFBOARD was ours: we never flew, so disarm (or, if the
        vehicle refuses because it is in the air, hand it AUTO.LAND without waiting)."""
        link = self.link
        try:
            if not link.state.armed:
                return True
            if link.state.landed_state == "ON_GROUND" and link.disarm().ok:
                return True
            res = link.land()
            self._event(f"abort: land command {res}", "INFO" if res.ok else "WARNING")
        except FlightstackError as exc:
            self._event(f"abort: stand-down not confirmed: {exc}", "WARNING")
        return False

    def _land_after_abort(self) -> bool:
        """Command AUTO.LAND (again each second while refused or unanswered), keep the
        setpoint stream, wait until on the ground, then disarm."""
        link, mode = self.link, self.monitors.mode
        t0 = self.now
        last_try = -math.inf
        try:
            while not self._landed():
                if self.now - t0 > self.cfg.recover.land_timeout_s:
                    self._event("abort: vehicle not seen on the ground", "WARNING")
                    return False
                st = link.state
                v = mode.check(self.now, st.flight_mode, st.armed, st.last_heartbeat_time)
                if v is not None and v.hands_off:  # never fight the pilot for the vehicle
                    self._event(f"abort: {v}", "WARNING")
                    return self._hands_off(self._land_timeout_left(t0))
                if st.armed and st.flight_mode != "AUTO.LAND" and self.now - last_try >= 1.0:
                    res = link.land()
                    last_try = self.now
                    self._event(f"abort: land command {res}", "INFO" if res.ok else "WARNING")
                    if res.ok:
                        mode.expect(self.now, "AUTO.LAND")
                self.now = self.clock.next_tick()
                self._receive()
                self._send(self._hover_command(self._state))
            if link.state.armed:
                link.disarm()
            return True
        except FlightstackError as exc:
            self._event(f"abort: landing not confirmed: {exc}", "WARNING")
            return False

    def _land_timeout_left(self, t0: float) -> float:
        return max(0.0, self.cfg.recover.land_timeout_s - (self.now - t0))

    def _hands_off(self, timeout_s: float | None = None) -> bool:
        """A pilot (or the kill switch) has the vehicle: no command, no mode, no
        disarm; log until it is disarmed on the ground (or ``[recover]
        land_timeout_s``). The setpoint stream goes on as a hold where the vehicle
        is: it is what PX4 flies if the pilot hands back to OFFBOARD (and what
        keeps a lockstep SITL's clock going)."""
        self._event("abort: hands off: no more commands; logging until the vehicle is down")
        timeout = self.cfg.recover.land_timeout_s if timeout_s is None else timeout_s
        t0, link = self.now, self.link
        try:
            while link.state.armed or link.state.landed_state not in ("ON_GROUND", "UNDEFINED"):
                if self.now - t0 > timeout:
                    self._event("abort: vehicle not seen down and disarmed", "WARNING")
                    return False
                self.now = self.clock.next_tick()
                self._receive()
                s = self._state
                if s is not None:
                    self.balance.set_reference(s.p, s.yaw)
                self._send(self._hover_command(s))
            self._event(f"abort: the vehicle is down and disarmed ({link.state.flight_mode})")
            return True
        except FlightstackError as exc:
            self._event(f"abort: hands off, the end not seen: {exc}", "WARNING")
            return False

    def _finish(self, success: bool, reason: str, last_phase: str | None = None) -> Outcome:
        out = Outcome(
            success=success,
            reason=reason,
            last_phase=last_phase or self.phase,
            t_end=self.now - (self.t0 or 0.0),
            t_throw_start=self.t_throw,
            t_release=self.t_release,
            ticks=self.ticks,
            compute_ms=self.compute_ms,
            landed=success,
        )
        self._write(
            ExperimentResult.TOPIC,
            ExperimentResult(
                t=self.now,
                outcome="success" if success else "abort",
                reason=reason,
                last_phase=out.last_phase,
                throw_start=self.t_throw,
                release=self.t_release,
                ticks=self.ticks,
                compute_ms_p99=out.compute_p99(),
            ),
            self.now,
        )
        return out
