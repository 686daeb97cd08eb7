"""The SITL's quad-pole world: N vehicles with emulated inner loops and one pole.

Physics (issue 3, equation numbers of the seed): each vehicle is a rigid body
``p'' = R e_z a_q - g e_z``, ``R' = R [Omega]x`` (quaternion state), driven by
an emulated inner loop (rate and thrust lags, angular-acceleration limit,
thrust mapping with a mismatch factor, thrust saturated to the vehicle config's
[a_q_min, a_q_max]: :func:`real_thrust_accel`), resting on a flat ground. The pole is
either on a vehicle ((26)-(29), (47)-(48), normal force (63) in 3D), free
((16), (22), (25) with drag (10)-(15)) or resting on the ground. Fixed-step RK4
at ``rate_hz``; the step functions live in :mod:`sitl.dynamics`.

Mode changes are found at substep resolution: a compiled call advances all
substeps of a :meth:`World.step`, and if a per-substep event flag is set
(F_N < 0, tilt beyond the cup, touchdown, lift-off, the pole's tip on the
ground) the states after that substep are taken, the transition applied and the
rest of the step run from there.

Ground contact: a vehicle below ``ground_z`` stops (no penetration), settles
level with its yaw kept and rests (no sliding) until its thrust exceeds its
weight. Not modelled: the pole acting on the vehicle (the seed's assumption),
tipping over on a hard landing, and an impulse on the pole when its carrier
touches down.

Catching: a free pole whose lower end comes down into a vehicle's cup (within
``catch_radius`` of its centre, moving into it along the vehicle's thrust axis, not
tilted beyond the cup's limit) sits on that vehicle from the substep it happens:
a plastic impact at the end (:func:`planner.models.free_to_attached`), the vehicle
unaffected. The vehicle that released the pole does not catch it back within
``catch_holdoff_s``.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field, replace
from typing import NamedTuple

import numpy as np

from planner import frames, models
from planner.config import PoleConfig, VehicleConfig, param
from planner.errors import ConfigError
from sitl import dynamics as dyn
from sitl import truth

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class PhysicsConfig:
    """The ``[physics]`` table of ``sitl.toml``: the emulated world."""

    rate_hz: float = param(
        1000.0, unit="Hz", lo=500.0, hi=2000.0, doc="fixed RK4 step rate of the physics"
    )
    thrust_mismatch: float = param(
        1.0,
        unit="-",
        lo=0.5,
        hi=1.5,
        doc="real a_q / a_q of the vehicle config's thrust mapping (a thrust curve is never "
        "exact); the real a_q is then saturated to the vehicle's [a_q_min, a_q_max]",
    )
    drag_mismatch: float = param(
        1.0, unit="-", lo=0.0, hi=3.0, doc="real pole drag / the pole config's drag (0: no drag)"
    )
    ground_z: float = param(0.0, unit="m", lo=-10.0, hi=10.0, doc="height of the flat ground")
    start: str = param(
        "hover",
        unit="-",
        choices=("hover", "ground"),
        doc="hover: vehicles hover at the start point, the pole balanced on vehicle 1, all held "
        "still until the autopilot releases them; ground: disarmed on the ground, pole lying "
        "beside vehicle 1",
    )
    start_position: tuple[float, ...] = param(
        (0.0, 0.0, 2.0),
        unit="m",
        doc="start point of vehicle 1 (z ignored for start = ground); the seed's throw dips "
        "1.0 m below where it starts",
    )
    start_yaw: float = param(
        0.0,
        unit="deg",
        lo=-180.0,
        hi=180.0,
        doc="heading of the vehicles at the start, from +x toward +y (a vehicle set down "
        "by hand never faces exactly +x)",
    )
    vehicle_spacing: float = param(
        2.0, unit="m", lo=0.0, hi=50.0, doc="vehicles 2..N start this far apart along +y"
    )
    pole_ground_offset: tuple[float, ...] = param(
        (0.0, -0.5),
        unit="m",
        doc="start = ground: (x, y) of the lying pole's centre from vehicle 1",
    )
    hard_landing_speed: float = param(
        1.0, unit="m/s", lo=0.1, hi=10.0, doc="touchdown speed above which a landing is hard"
    )
    catch_radius: float = param(
        0.03,
        unit="m",
        lo=0.0,
        hi=0.5,
        doc="a free pole whose lower end comes down into a vehicle's cup within this of its "
        "centre is caught (0: never)",
    )
    catch_holdoff_s: float = param(
        0.2,
        unit="s",
        lo=0.0,
        hi=10.0,
        doc="a vehicle does not catch the pole it released this soon",
    )
    jit: bool = param(
        True,
        unit="-",
        doc="compile the step functions with the C compiler at start (about 1 s); false uses "
        "CasADi's virtual machine (about 3x slower)",
    )

    def validate(self) -> None:
        if len(self.start_position) != 3:
            raise ConfigError(f"start_position = {self.start_position!r} must have 3 numbers")
        if len(self.pole_ground_offset) != 2:
            raise ConfigError(f"pole_ground_offset = {self.pole_ground_offset!r} needs 2 numbers")


@dataclass(frozen=True)
class WorldEvent:
    """A mode change of the world, found at substep resolution.

    ``kind``: ``release`` (F_N < 0, the pole leaves its carrier), ``fell_off``
    (tilt from the vertical beyond ``PoleConfig.cup_tilt_limit``), ``pole_ground``
    (the free pole's lower tip reached the ground; it rests), ``vehicle_ground``
    (touchdown; ``hard`` in the text above ``hard_landing_speed``),
    ``vehicle_liftoff``, ``catch`` (a vehicle caught the free pole). ``vehicle`` is the
    0-based index, or None. ``truth``: for the pole leaving its carrier (``release``,
    ``fell_off``) or a vehicle catching it, the
    :meth:`World.truth_messages` at that substep, so that the truth log can carry
    the exact release state (issue 4's criterion), not the next sample's.
    """

    t: float
    kind: str
    vehicle: int | None
    text: str
    truth: tuple = field(default=(), compare=False, repr=False)


@dataclass(frozen=True)
class VehicleTruth:
    """One vehicle, our frame, SI: q is (w, x, y, z) body (FLU) to world, omega FLU body rates."""

    t: float
    p: np.ndarray
    v: np.ndarray
    q: np.ndarray
    omega: np.ndarray
    acc: np.ndarray
    on_ground: bool
    a_q: float = 0.0


@dataclass(frozen=True)
class PoleTruth:
    """The pole, our frame, SI; n points from the support to the centre (24), (27).

    ``F_N`` (N) is the normal force at the end of the last substep, 0 unless
    attached. ``a, b, a_dot, b_dot`` are L n_x, L n_y and their rates (27) in
    every mode.
    """

    t: float
    p: np.ndarray
    v: np.ndarray
    n: np.ndarray
    omega: np.ndarray
    attached: bool
    carrier: int | None
    F_N: float
    a: float
    b: float
    a_dot: float
    b_dot: float
    resting: bool


class WorldSample(NamedTuple):
    """The world at one substep as plain floats: what motion capture and the truth log read
    (:meth:`World.sample`, :meth:`World.step_to`). A NamedTuple: made at the mocap rate."""

    t: float
    x: tuple[list[float], ...]  #: each vehicle's state, dynamics layout (p, v, q, Omega, a_q)
    on_ground: tuple[bool, ...]
    s_p: list[float]  #: the pole's state (24); attached: its free-flight form (the truth)
    mode: str  #: "attached", "free" or "resting"
    carrier: int | None
    F_N: float  #: normal force (63), 0 unless attached


@dataclass
class _Vehicle:
    x: np.ndarray  # dynamics layout: p, v, q, omega, a_q
    rates_cmd: np.ndarray = field(default_factory=lambda: np.zeros(3))
    thrust_norm: float = 0.0
    armed: bool = False
    held: bool = False
    on_ground: bool = False
    thrust_scale: float = 1.0
    u: np.ndarray = field(default_factory=lambda: np.zeros(dyn.NU))
    acc: np.ndarray = field(default_factory=lambda: np.zeros(3))  # p'' at the last substep


def real_thrust_accel(
    vehicle: VehicleConfig, thrust_norm: float, mismatch: float = 1.0, scale: float = 1.0
) -> float:
    """The mass-normalised thrust a_q (m/s^2) an armed vehicle's motors settle at for the
    normalised thrust command ``thrust_norm`` (the target of the thrust lag).

    Three effects, in the order they act on a real vehicle:

    1. the thrust curve: ``mismatch * VehicleConfig.thrust_to_accel(u)``; ``mismatch``
       (``physics.thrust_mismatch``) is how far the real curve is off the one the
       flight stack encodes with (a real thrust curve is never exactly known);
    2. the motors' physical limits: saturation to [``a_q_min``, ``a_q_max``] of the
       vehicle config (issue 3). The bounds are of the *real* acceleration, not of the
       command: an armed quad idles at ``a_q_min`` (PX4 keeps armed motors spinning) and
       cannot exceed ``a_q_max`` whatever it is told. A mismatch below 1 can leave part
       of the range out of reach (u = 1 gives less than ``a_q_max``); it never widens it;
    3. an injected ``thrust_loss`` (``scale``): a physical fault (a failing motor or
       battery), so it scales the saturated thrust, the limits included (scale 0: no
       thrust at all, not ``a_q_min``).

    Disarmed motors give no thrust (the world sets 0, not this).
    """
    a = mismatch * vehicle.thrust_to_accel(thrust_norm)
    return scale * min(max(a, vehicle.a_q_min), vehicle.a_q_max)


_ATTACHED, _FREE, _RESTING = "attached", "free", "resting"
_DETACH = ("release", "fell_off", "catch")  # events with the truth at their substep


def _body_z(q: np.ndarray) -> np.ndarray:
    """The body z axes (3, K) of the unit quaternions (w, x, y, z) in the columns of q."""
    w, x, y, z = q
    return np.array([2 * (x * z + w * y), 2 * (y * z - w * x), 1 - 2 * (x * x + y * y)])


#: m/s: no body moves faster relative to another (the catch test's prefilter; a thrown
#: pole and a vehicle reach ~10 m/s)
_MAX_SPEED = 100.0


def _first_event(flags: np.ndarray) -> int | None:
    """Index of the first substep whose event flag is set (> 0.5), or None."""
    for k, f in enumerate(flags.tolist()):  # a handful of floats: cheaper than numpy calls
        if f > 0.5:
            return k
    return None


class World:
    """Vehicles and one pole, stepped in lockstep by the SITL's clock.

    Indices are 0-based (vehicle i is MAVLink system i + 1). Contract for the
    autopilot:

    - ``command(i, rates_flu, thrust_norm)`` holds until the next command (zero-
      order hold over the substeps); thrust is clipped to [0, 1] and mapped by
      :func:`real_thrust_accel` (``VehicleConfig.thrust_to_accel`` times
      ``thrust_mismatch``, saturated to [a_q_min, a_q_max], times the fault scale);
      non-finite values raise ValueError (drop them before).
    - ``set_armed(i, False)``: motors off, the thrust decays with ``thrust_tau``.
    - Start ``hover``: every vehicle at its start point with a_q = g, armed and
      held (``set_held(i, False)`` lets go, with zero velocity and rates); the
      pole upright on vehicle 0. Start ``ground``: disarmed, resting, pole lying.
    - ``step(dt)``: dt a positive multiple of 1/rate_hz, any split gives
      bit-identical states; returns the :class:`WorldEvent` list of the interval.
    - Truth queries are cheap (a few us) and return copies.
    """

    def __init__(
        self,
        vehicle: VehicleConfig,
        pole: PoleConfig,
        physics: PhysicsConfig,
        n_vehicles: int = 1,
        seed: int = 0,
    ) -> None:
        if n_vehicles < 1:
            raise ValueError(f"n_vehicles = {n_vehicles} must be at least 1")
        self.vehicle_config = vehicle
        self.pole_config = pole
        self.physics = physics
        self.n_vehicles = n_vehicles
        self.seed = seed  # the physics has no noise; kept for the run metadata
        self.rate_hz = float(physics.rate_hz)
        self.h = 1.0 / self.rate_hz
        self._k = 0  # substeps done; t = k h without drift
        dm = physics.drag_mismatch
        self._params = dyn.params_vector(
            self.h, vehicle.rate_tau, vehicle.thrust_tau, vehicle.ang_accel_max,
            pole.L, pole.mass, pole.c_z * dm, pole.c_xy * dm, pole.c_rot * dm,
            physics.ground_z, pole.cup_tilt_limit,
        )  # fmt: skip
        self._steppers: dict[tuple[str, int, int], dyn.Stepper] = {}
        self._inputs_of: dict[dyn.Stepper, tuple] = {}  # what each stepper's inputs hold
        self._sin2_limit = math.sin(pole.cup_tilt_limit) ** 2
        self._vehicles: list[_Vehicle] = []
        x0, y0, z0 = physics.start_position
        hover = physics.start == "hover"
        for i in range(n_vehicles):
            x = np.zeros(dyn.NV)
            x[0:3] = (x0, y0 + i * physics.vehicle_spacing, z0 if hover else physics.ground_z)
            half = math.radians(physics.start_yaw) / 2.0
            x[6], x[9] = math.cos(half), math.sin(half)  # (w, x, y, z) about +z
            veh = _Vehicle(x=x, armed=hover, held=hover, on_ground=not hover)
            if hover:
                x[13] = models.G
                veh.thrust_norm = vehicle.accel_to_thrust(models.G / physics.thrust_mismatch)
            self._vehicles.append(veh)
            self._update_input(i)
        self._xa = np.zeros(4)  # a, b, a_dot, b_dot while attached
        self._sp = np.zeros(dyn.NF)  # while attached: its free-flight form (24), the truth
        self._xf = np.zeros(dyn.NF)  # s_p while free or resting
        self._F_N = 0.0
        self._released: tuple[int, float] | None = None  # (vehicle, time) of the last release
        if hover:
            self._mode, self._carrier = _ATTACHED, 0
            self._refresh_pole()
        else:
            self._mode, self._carrier = _RESTING, None
            dx, dy = physics.pole_ground_offset
            self._xf[0:3] = (x0 + dx, y0 + dy, physics.ground_z)
            self._xf[6:9] = (1.0, 0.0, 0.0)
        for kind in ("vehicle", "attached", "free"):
            dyn.step_function(kind, physics.jit)  # compile now, not in the first step

    # ------------------------------------------------------------------ inputs

    @property
    def t(self) -> float:
        """Sim time, s."""
        return self._k / self.rate_hz

    def _check_index(self, i: int) -> _Vehicle:
        if not 0 <= i < self.n_vehicles:
            raise IndexError(f"vehicle index {i} outside 0..{self.n_vehicles - 1}")
        return self._vehicles[i]

    def _update_input(self, i: int) -> None:
        veh = self._vehicles[i]
        if veh.armed:
            veh.u[0] = real_thrust_accel(
                self.vehicle_config, veh.thrust_norm, self.physics.thrust_mismatch,
                veh.thrust_scale,
            )  # fmt: skip
            veh.u[1:4] = veh.rates_cmd
        else:
            veh.u[:] = 0.0  # motors off: no thrust, no rate control

    def command(self, i: int, rates_flu, thrust_norm: float) -> None:
        """Inner-loop setpoint of vehicle i: FLU body rates (rad/s), thrust in [0, 1] (clipped)."""
        veh = self._check_index(i)
        rates = np.array(rates_flu, dtype=float).reshape(3)  # a copy of its own
        if not all(map(math.isfinite, (*rates.tolist(), thrust_norm))):  # floats: no numpy
            raise ValueError(f"non-finite setpoint for vehicle {i}: {rates}, {thrust_norm}")
        veh.rates_cmd = rates
        veh.thrust_norm = min(max(float(thrust_norm), 0.0), 1.0)
        self._update_input(i)

    def set_armed(self, i: int, armed: bool) -> None:
        """Motors on or off (disarmed: zero thrust, through the thrust lag)."""
        self._check_index(i).armed = bool(armed)
        self._update_input(i)

    def set_thrust_scale(self, i: int, s: float) -> None:
        """Fault injection: real thrust scaled by s (>= 0)."""
        if not (math.isfinite(s) and s >= 0.0):
            raise ValueError(f"thrust scale {s} must be finite and >= 0")
        self._check_index(i).thrust_scale = float(s)
        self._update_input(i)

    def set_held(self, i: int, held: bool) -> None:
        """The experimenter's hand: vehicle i held still at its pose, the pole on it upright."""
        veh = self._check_index(i)
        veh.held = bool(held)
        if held:
            veh.x[3:6] = 0.0
            veh.x[10:13] = 0.0
            if self._mode == _ATTACHED and self._carrier == i:
                self._xa[:] = 0.0
        self._refresh_vehicle(i)
        self._refresh_pole()

    def push_pole(self, d_omega_y: float) -> None:
        """Fault injection: add d_omega_y (rad/s) to the pole's tilt rate about the world y axis.

        Attached: n' gains d e_y x n, so a_dot += L d n_z (= L d upright); free:
        Omega gains the part of d e_y normal to n. Ignored while held or resting.
        """
        if self._mode == _ATTACHED:
            if self._vehicles[self._carrier].held:
                log.debug("push_pole ignored: the pole is held")
                return
            L = self.pole_config.L
            zeta = models.zeta(self._xa[0], self._xa[1], L)
            self._xa[2] += d_omega_y * zeta
            self._refresh_pole()
        elif self._mode == _FREE:
            n = self._xf[6:9]
            e_y = np.array([0.0, 1.0, 0.0])
            self._xf[9:12] += d_omega_y * (e_y - n[1] * n)

    def set_vehicle_state(
        self,
        i: int,
        p,
        v=(0.0, 0.0, 0.0),
        q=(1.0, 0.0, 0.0, 0.0),
        omega=(0.0, 0.0, 0.0),
        a_q: float | None = None,
    ) -> None:
        """Scenario setup: put vehicle i in the air at this state (a_q defaults to g)."""
        veh = self._check_index(i)
        q = np.asarray(q, dtype=float)
        a = models.G if a_q is None else a_q
        veh.x[:] = np.concatenate([p, v, q / np.linalg.norm(q), omega, [a]])
        veh.on_ground = False
        self._refresh_vehicle(i)
        self._refresh_pole()

    def set_pole_attached(self, i: int, a=0.0, b=0.0, a_dot=0.0, b_dot=0.0) -> None:
        """Scenario setup: put the pole on vehicle i with deflection (27) (a, b) and rates."""
        self._check_index(i)
        if a * a + b * b >= self._sin2_limit * self.pole_config.L**2:
            raise ValueError(f"deflection ({a}, {b}) is beyond the cup's tilt limit")
        self._mode, self._carrier = _ATTACHED, i
        self._xa[:] = (a, b, a_dot, b_dot)
        self._refresh_pole()

    def set_pole_free(self, s_p) -> None:
        """Scenario setup: the pole in free flight at s_p = (p, v, n, Omega) (24)."""
        s = np.asarray(s_p, dtype=float).reshape(dyn.NF).copy()
        s[6:9] /= np.linalg.norm(s[6:9])
        self._mode, self._carrier = _FREE, None
        self._xf[:] = s

    def _refresh_vehicle(self, i: int) -> None:
        """Recompute the cached acceleration after a state change outside the step functions."""
        veh = self._vehicles[i]
        if veh.on_ground or veh.held:
            veh.acc[:] = 0.0
        else:
            R = frames.quat_to_rotmat(veh.x[6:10])
            veh.acc[:] = models.vehicle_acceleration(R, veh.x[13])

    def _refresh_pole(self) -> None:
        """Recompute the attached pole's truth and F_N (63) after a change outside a step."""
        if self._mode != _ATTACHED:
            return
        veh = self._vehicles[self._carrier]
        x, L = veh.x, self.pole_config.L
        a, b, a_dot, b_dot = self._xa
        self._sp[:] = models.attached_to_free(x[0:3], x[3:6], a, b, a_dot, b_dot, L)
        frozen = veh.on_ground or veh.held
        # as in the step function: a vehicle that does not move is a_q = g with R level
        a_eff = models.G if frozen else x[13]
        R_eff = np.eye(3) if frozen else frames.quat_to_rotmat(x[6:10])
        s_qp = np.concatenate([x[0:6], R_eff.ravel(), self._xa])
        u_q = np.concatenate([[a_eff], x[10:13]])
        self._F_N = float(models.normal_force_3d(s_qp, u_q, L, self.pole_config.mass))

    # ------------------------------------------------------------------ stepping

    def _stepper(self, kind: str, n: int, owner: int) -> dyn.Stepper:
        """A stepper of its own per vehicle (owner i, the free pole -1): results stay apart."""
        st = self._steppers.get((kind, n, owner))
        if st is None:
            st = dyn.Stepper(kind, self.physics.jit, n, self._params)
            self._steppers[(kind, n, owner)] = st
        return st

    def step(self, dt: float) -> list[WorldEvent]:
        """Advance by dt (a positive multiple of 1 / rate_hz); returns the events on the way."""
        n_float = dt * self.rate_hz
        n = round(n_float)
        if n < 1 or abs(n - n_float) > 1e-6 * max(1.0, n_float):
            raise ValueError(f"dt = {dt} s is not a positive multiple of 1/rate_hz = {self.h} s")
        return self._run(n, (), [])

    def step_to(self, points: list[int]) -> tuple[list[WorldEvent], list[WorldSample]]:
        """Advance to substep ``points[-1]`` (substeps counted from t = 0), with a
        :meth:`sample` at each of the increasing ``points``, as if stepped from point to
        point (bit-identical: any split gives the same states), but in as few compiled
        calls as the events allow. Returns the events and the samples (one per point)."""
        if not points or points[0] <= self._k or sorted(set(points)) != list(points):
            raise ValueError(f"points {points} must increase from beyond substep {self._k}")
        samples: list[WorldSample] = []
        events = self._run(points[-1] - self._k, points, samples)
        return events, samples

    def _run(self, n: int, points, samples: list[WorldSample]) -> list[WorldEvent]:
        events: list[WorldEvent] = []
        while n > 0:
            m = len(events)
            done = self._advance(min(n, dyn.MAX_CHUNK), events, points, samples)
            n -= done
            for j in range(m, len(events)):  # _advance stops at the event's substep
                if events[j].kind in _DETACH:
                    events[j] = replace(events[j], truth=tuple(self.truth_messages()))
        return events

    def _advance(self, n: int, events: list[WorldEvent], points=(), samples=None) -> int:
        """Run up to n substeps, stopping after the first with an event; returns the count.
        A sample for each of ``points`` (absolute substeps) inside the run goes to
        ``samples``: from the steppers' columns before the run's last substep, from the
        state (with the event's transition applied) at it."""
        runs = []  # (vehicle index or None for the free pole, stepper)
        k_event = n
        for i, veh in enumerate(self._vehicles):
            carrying = self._mode == _ATTACHED and self._carrier == i
            st = self._stepper("attached" if carrying else "vehicle", n, i)
            if carrying:
                st.x0[: dyn.NV] = veh.x
                st.x0[dyn.NV :] = self._xa
            else:
                st.x0[:] = veh.x
            frozen, resting = veh.on_ground or veh.held, veh.on_ground and not veh.held
            key = (*veh.u.tolist(), frozen, resting)
            if self._inputs_of.get(st) != key:  # the stepper's buffers keep them otherwise
                self._inputs_of[st] = key
                st.inputs[0][:] = veh.u[:, None]
                mode = st.inputs[1]
                mode[0] = 1.0 if frozen else 0.0
                mode[1] = 1.0 if resting else 0.0
            st.run()
            runs.append((i, st))
            k = _first_event(st.Y[dyn.Y_EV])
            if k is not None and k < k_event:
                k_event = k + 1
        catch = None
        if self._mode == _FREE:
            st = self._stepper("free", n, -1)
            st.x0[:] = self._xf
            st.run()
            runs.append((None, st))
            k = _first_event(st.Y[dyn.Y_EV])
            if k is not None and k < k_event:
                k_event = k + 1
            hit = self._first_catch(runs, n)
            if hit is not None and hit[0] < k_event:
                k_event, catch = hit[0] + 1, hit[1]
        j = k_event - 1  # column of the last substep taken
        k0 = self._k
        for p in points:
            if k0 < p < k0 + k_event:  # no event before the run's last substep: mode as now
                samples.append(self._column_sample(runs, p - k0 - 1, p / self.rate_hz))
        self._k += k_event
        t = self.t
        for i, st in runs:
            y = st.Y[:, j]
            event = y[dyn.Y_EV] > 0.5
            if i is None:
                self._xf[:] = st.X[:, j]
                if event and catch is None:
                    self._pole_to_rest(t, events)
                continue
            veh = self._vehicles[i]
            carrying = self._mode == _ATTACHED and self._carrier == i
            veh.x[:] = st.X[: dyn.NV, j]
            veh.acc[:] = y[dyn.Y_ACC]
            if carrying:
                self._xa[:] = st.X[dyn.NV :, j]
                self._sp[:] = y[dyn.Y_SP]
                self._F_N = float(y[dyn.Y_FN])
            if not event:
                continue
            if veh.on_ground and y[dyn.Y_LIFT] > 0.0:
                veh.on_ground = False
                events.append(WorldEvent(t, "vehicle_liftoff", i, "thrust exceeds weight"))
            elif not veh.on_ground and y[dyn.Y_Z] < self.physics.ground_z:
                self._touchdown(i, t, events)
            if carrying:
                if self._F_N < 0.0:
                    self._leave(i, t, "release", f"F_N = {self._F_N:.4f} N", events)
                elif y[dyn.Y_TILT] > self._sin2_limit:
                    tilt = math.degrees(math.asin(math.sqrt(min(y[dyn.Y_TILT], 1.0))))
                    self._leave(i, t, "fell_off", f"tilt {tilt:.1f} deg from vertical", events)
        if catch is not None:  # after the vehicles' states at this substep are in
            self._catch(catch, t, events)
        if self._k in points:
            samples.append(self.sample())
        return k_event

    def _column_sample(self, runs: list, j: int, t: float) -> WorldSample:
        """:meth:`sample` after substep column j of the steppers just run (the same floats
        that the state holds after a step to there)."""
        xs = []
        s_p, F_N = None, 0.0
        for i, st in runs:
            if i is None:  # the free pole
                s_p = st.X[:, j].tolist()
                continue
            xs.append(st.X[: dyn.NV, j].tolist())
            if self._mode == _ATTACHED and self._carrier == i:
                s_p = st.Y[dyn.Y_SP, j].tolist()
                F_N = float(st.Y[dyn.Y_FN, j])
        if s_p is None:  # resting: no stepper moves it
            s_p = self._xf.tolist()
        ground = tuple(veh.on_ground for veh in self._vehicles)
        return WorldSample(t, tuple(xs), ground, s_p, self._mode, self._carrier, F_N)

    def _touchdown(self, i: int, t: float, events: list[WorldEvent]) -> None:
        veh = self._vehicles[i]
        speed = float(np.linalg.norm(veh.x[3:6]))
        hard = speed > self.physics.hard_landing_speed
        R = frames.quat_to_rotmat(veh.x[6:10])
        yaw = math.atan2(R[1, 0], R[0, 0])
        veh.x[2] = self.physics.ground_z
        veh.x[3:6] = 0.0
        veh.x[6:10] = (math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2))  # settles level on its legs
        veh.x[10:13] = 0.0
        veh.acc[:] = 0.0
        veh.on_ground = True
        text = f"touchdown at {speed:.2f} m/s" + (" (hard)" if hard else "")
        events.append(WorldEvent(t, "vehicle_ground", i, text))

    def _leave(self, i: int, t: float, kind: str, text: str, events: list[WorldEvent]) -> None:
        """The pole leaves vehicle i with the state ``attached_to_free`` gave at this substep
        ((26), (27), (29), (43)): continuous across the release."""
        self._xf[:] = self._sp
        self._mode, self._carrier = _FREE, None
        self._F_N = 0.0
        self._released = (i, t)
        events.append(WorldEvent(t, kind, i, text))

    def _first_catch(self, runs: list, n: int) -> tuple[int, int] | None:
        """(column, vehicle) of the first substep of this run at which a vehicle catches
        the free pole, from the steppers' columns (the pole and the vehicles do not
        interact otherwise, so they are stepped apart and met here)."""
        radius = self.physics.catch_radius
        free = next((st for i, st in runs if i is None), None)
        if radius <= 0.0 or free is None:
            return None
        L = self.pole_config.L
        X = free.X[:, :n]
        # The tip is within L of the centre, and in this run nothing moves by more than
        # _MAX_SPEED * its duration: a vehicle farther from the centre at the run's first
        # substep than L + radius + twice that is not reached (the common case, in floats).
        reach = L + radius + 2.0 * _MAX_SPEED * n / self.rate_hz
        centre = X[0:3, 0].tolist()
        tip = v_tip = None  # the rest only once a vehicle may be near (every free tick runs this)
        best: tuple[int, int] | None = None
        for i, st in runs:
            if i is None:
                continue
            Xq = st.X[:, :n]
            if math.dist(centre, Xq[0:3, 0].tolist()) > reach:
                continue
            if tip is None:
                p, v, nn, w = X[0:3], X[3:6], X[6:9], X[9:12]
                up = nn * np.where(nn[2] >= 0.0, 1.0, -1.0)  # from the lower end to the centre
                tip = p - L * up
            near = np.sum((tip - Xq[0:3]) ** 2, axis=0) < radius * radius
            if not near.any():  # the common case: nowhere near this vehicle
                continue
            if v_tip is None:
                # Omega x up row by row, as np.cross computes it (the same floats), which
                # costs ~30 us on a 3 x n array, more than all of this did otherwise
                (wx, wy, wz), (ux, uy, uz) = w, up
                v_tip = v - L * np.array([wy * uz - wz * uy, wz * ux - wx * uz, wx * uy - wy * ux])
                t = (self._k + 1 + np.arange(n)) / self.rate_hz
                upright = up[2] >= math.cos(self.pole_config.cup_tilt_limit)
            ez = _body_z(Xq[6:10])
            into = np.sum((v_tip - Xq[3:6]) * ez, axis=0) < 0.0
            ok = near & into & upright
            if self._released is not None and self._released[0] == i:
                ok &= t - self._released[1] > self.physics.catch_holdoff_s
            hits = np.flatnonzero(ok)
            if hits.size and (best is None or hits[0] < best[0]):
                best = (int(hits[0]), i)
        return best

    def _catch(self, i: int, t: float, events: list[WorldEvent]) -> None:
        """Vehicle i caught the free pole at this substep (see the module docstring)."""
        veh, L = self._vehicles[i], self.pole_config.L
        s = self._xf
        up = s[6:9] if s[8] >= 0.0 else -s[6:9]
        gap = float(np.linalg.norm(s[0:3] - L * up - veh.x[0:3]))
        v_tip = s[3:6] - L * np.cross(s[9:12], up)
        speed = float(np.linalg.norm(v_tip - veh.x[3:6]))
        self._xa[:] = models.free_to_attached(s, veh.x[3:6], L, self.pole_config.mass)
        self._mode, self._carrier = _ATTACHED, i
        self._refresh_pole()
        events.append(
            WorldEvent(t, "catch", i, f"{gap * 100:.1f} cm from the cup centre at {speed:.2f} m/s")
        )

    def _pole_to_rest(self, t: float, events: list[WorldEvent]) -> None:
        """The lower tip hit the ground: the pole falls over and lies flat, at rest."""
        L = self.pole_config.L
        p, v, n = self._xf[0:3], self._xf[3:6].copy(), self._xf[6:9]
        up = n if n[2] >= 0 else -n
        tip = p - L * up
        d = np.array([up[0], up[1], 0.0])
        d = d / np.linalg.norm(d) if np.linalg.norm(d) > 1e-9 else np.array([1.0, 0.0, 0.0])
        self._xf[0:3] = (tip[0] + L * d[0], tip[1] + L * d[1], self.physics.ground_z)
        self._xf[3:6] = 0.0
        self._xf[6:9] = d
        self._xf[9:12] = 0.0
        self._mode = _RESTING
        speed = float(np.linalg.norm(v))
        events.append(WorldEvent(t, "pole_ground", None, f"hit the ground at {speed:.2f} m/s"))

    # ------------------------------------------------------------------ truth

    def vehicle(self, i: int) -> VehicleTruth:
        """Truth of vehicle i (copies)."""
        veh = self._check_index(i)
        x = veh.x.copy()  # one copy, and views of it: nobody else holds it
        return VehicleTruth(
            self.t, x[0:3], x[3:6], x[6:10], x[10:13], veh.acc.copy(), veh.on_ground, float(x[13]),
        )  # fmt: skip

    def pole(self) -> PoleTruth:
        """Truth of the pole (copies)."""
        if self._mode == _ATTACHED:
            s = self._sp.copy()
            a, b, a_dot, b_dot = self._xa.tolist()
            return PoleTruth(
                self.t, s[0:3], s[3:6], s[6:9], s[9:12], True, self._carrier, self._F_N,
                a, b, a_dot, b_dot, False,
            )  # fmt: skip
        s = self._xf.copy()
        L = self.pole_config.L
        nx, ny, nz, wx, wy, wz = s[6:12].tolist()
        # n' = Omega x n (25), x and y components
        return PoleTruth(
            self.t, s[0:3], s[3:6], s[6:9], s[9:12], False, None, 0.0,
            L * nx, L * ny, L * (wy * nz - wz * ny), L * (wz * nx - wx * nz),
            self._mode == _RESTING,
        )  # fmt: skip

    def vehicle_pose(self, i: int) -> tuple[list[float], list[float]]:
        """Vehicle i's position and attitude (w, x, y, z) as plain floats (motion capture:
        the same values as :meth:`vehicle`, without its copies)."""
        x = self._check_index(i).x.tolist()
        return x[0:3], x[6:10]

    def pole_position_axis(self) -> tuple[list[float], list[float]]:
        """The pole's centre p and axis n as plain floats (the same values as :meth:`pole`)."""
        s = (self._sp if self._mode == _ATTACHED else self._xf).tolist()
        return s[0:3], s[6:9]

    def sample(self) -> WorldSample:
        """The world now as plain floats (see :class:`WorldSample`)."""
        attached = self._mode == _ATTACHED
        return WorldSample(
            self.t,
            tuple(veh.x.tolist() for veh in self._vehicles),
            tuple(veh.on_ground for veh in self._vehicles),
            (self._sp if attached else self._xf).tolist(),
            self._mode,
            self._carrier,
            float(self._F_N) if attached else 0.0,
        )

    def truth_messages(
        self, sample: WorldSample | None = None
    ) -> list[tuple[str, truth.TruthVehicle | truth.TruthPole | truth.TruthContact]]:
        """Topics ``/truth/vehicle`` (vehicle 0), ``/truth/vehicle2``, .., pole and contact,
        of the world now or of ``sample``."""
        # straight from the state as plain floats: the same values as the messages made
        # from vehicle() and pole() (truth.vehicle_message, ...), without their copies
        w = self.sample() if sample is None else sample
        t = w.t
        out = []
        for i, x in enumerate(w.x):
            topic = "/truth/vehicle" if i == 0 else f"/truth/vehicle{i + 1}"
            msg = truth.TruthVehicle(t, x[0:3], x[3:6], x[6:10], x[10:13], w.on_ground[i])
            out.append((topic, msg))
        attached = w.mode == _ATTACHED
        s = w.s_p
        out.append(("/truth/pole", truth.TruthPole(t, s[0:3], s[3:6], s[6:9], s[9:12], attached)))
        carrier = w.carrier if attached else -1
        contact = truth.TruthContact(t, attached, w.F_N, carrier, w.mode == _RESTING)
        out.append(("/truth/contact", contact))
        return out
