"""The throw plan: what the planner computes and the vehicle flies.

The plan file is the JSON of ``shared/DESIGN.md`` ("pole-throw-plan/1"): node
times, the 2D states (51)-(60) and inputs at the nodes (inputs piecewise linear
in t), F_N / m_p of (64), the parameters it was planned with, Ipopt's report and
the re-integration check. :func:`load_plan` validates every field and names the
file and the field it rejects.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from planner.errors import PlanFileError, VerificationError
from planner.models import throw_dynamics_2d

FORMAT = "pole-throw-plan/1"
STATE_NAMES = ("x_q", "z_q", "vx_q", "vz_q", "theta", "alpha", "alpha_dot")
INPUT_NAMES = ("a_q", "omega_y")
#: params every plan carries (others may be present).
REQUIRED_PARAMS = ("L", "m_p", "g", "T")
SOLVER_FIELDS = ("status", "iterations", "solve_time_s", "cost")


def _num(v, scale: float) -> str:
    return f"{v * scale:g}" if isinstance(v, int | float) else repr(v)


@dataclass
class Plan:
    """A throw plan: states and inputs at the nodes ``t`` (0..T).

    ``state`` is (K, 7) in :data:`STATE_NAMES` order, ``input`` (K, 2) in
    :data:`INPUT_NAMES` order, ``F_N_per_mass`` (K,) eq. (64) / m_p. ``params``
    holds at least L (pole half-length, m), m_p (kg), g and T; ``solver`` Ipopt's
    status, iterations, solve_time_s and cost; ``verification`` the deviation of
    the re-integrated inputs at T.
    """

    t: np.ndarray
    state: np.ndarray
    input: np.ndarray
    F_N_per_mass: np.ndarray
    params: dict[str, Any]
    solver: dict[str, Any]
    verification: dict[str, Any] = field(default_factory=dict)

    @property
    def T(self) -> float:
        """Duration of the maneuver (the release time), s."""
        return float(self.t[-1])

    @property
    def L(self) -> float:
        """Pole half-length the plan was made for, m."""
        return float(self.params["L"])

    def inner_loop_mismatch(self, vehicle) -> str | None:
        """How the inner loop this plan was made for (``params.input_lag``) differs
        from ``vehicle`` (a :class:`planner.config.VehicleConfig`), or None. A plan
        made without one (the seed's problem, or a file from before) says so."""
        lag = self.params.get("input_lag")
        if lag is None:
            return (
                "the plan was made without the vehicle's inner-loop lag (input_lag = false): "
                "its commands may exceed the bounds at the end of the throw"
            )
        diffs = []
        for key, unit, scale in (("thrust_tau", "ms", 1e3), ("rate_tau", "ms", 1e3),
                                 ("ang_accel_max", "rad/s^2", 1.0)):  # fmt: skip
            planned, have = lag.get(key), getattr(vehicle, key)
            if not isinstance(planned, int | float) or abs(planned - have) > 1e-9 * max(1, have):
                diffs.append(f"{key} {_num(planned, scale)} {unit} (vehicle.toml {have * scale:g})")
        if not diffs:
            return None
        return "the plan was made for another inner loop: " + ", ".join(diffs)

    def input_at(self, t: float) -> np.ndarray:
        """(a_q, Omega_y) at time t: linear between nodes, held outside [0, T]."""
        return np.array([np.interp(t, self.t, self.input[:, i]) for i in range(2)])

    def state_at(self, t: float) -> np.ndarray:
        """The 2D state at time t (clamped to [0, T]).

        Cubic Hermite between the nodes with the slopes of the model (51)-(60),
        so it is O(h^4) accurate and consistent with the plan's dynamics. For many
        times at once, :meth:`states_at`.
        """
        return self.states_at([t])[0]

    def inputs_at(self, ts) -> np.ndarray:
        """:meth:`input_at` at every time of ``ts``: (len(ts), 2)."""
        ts = np.asarray(ts, dtype=float)
        return np.column_stack([np.interp(ts, self.t, self.input[:, i]) for i in range(2)])

    def states_at(self, ts) -> np.ndarray:
        """:meth:`state_at` at every time of ``ts``, (len(ts), 7), in one pass (a
        controller's reference on its tick grid: the model evaluated once per node)."""
        ts = np.clip(np.asarray(ts, dtype=float), float(self.t[0]), float(self.t[-1]))
        k = np.clip(np.searchsorted(self.t, ts, side="right") - 1, 0, len(self.t) - 2)
        t0 = self.t[k]
        h = (self.t[k + 1] - t0)[:, None]
        s = ((ts - t0)[:, None]) / h
        # the model's slopes at every node: (51)-(60) on the nodes' rows at once
        # (throw_dynamics_2d is elementwise; its flat result stacks the 7 rows)
        slopes = throw_dynamics_2d(self.state.T, self.input.T, self.L).reshape(7, -1).T
        x0, x1, d0, d1 = self.state[k], self.state[k + 1], slopes[k], slopes[k + 1]
        h00 = 2 * s**3 - 3 * s**2 + 1
        h10 = s**3 - 2 * s**2 + s
        h01 = -2 * s**3 + 3 * s**2
        h11 = s**3 - s**2
        return h00 * x0 + h10 * h * d0 + h01 * x1 + h11 * h * d1

    def final_state(self) -> np.ndarray:
        return self.state[-1].copy()

    def to_json(self) -> dict[str, Any]:
        """The plan file's JSON object (DESIGN.md, "pole-throw-plan/1")."""
        return {
            "format": FORMAT,
            "t": _floats(self.t),
            "state": {n: _floats(self.state[:, i]) for i, n in enumerate(STATE_NAMES)},
            "input": {n: _floats(self.input[:, i]) for i, n in enumerate(INPUT_NAMES)},
            "F_N_per_mass": _floats(self.F_N_per_mass),
            "params": _plain(self.params),
            "solver": _plain(self.solver),
            "verification": _plain(self.verification),
        }


def _floats(a) -> list[float]:
    return [float(v) for v in np.asarray(a, dtype=float).ravel()]


def _plain(obj: Any) -> Any:
    """numpy scalars/arrays and tuples to plain JSON types."""
    if isinstance(obj, dict):
        return {str(k): _plain(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple | np.ndarray):
        return [_plain(v) for v in obj]
    if isinstance(obj, np.generic):
        return obj.item()
    return obj


def check_verification(plan: Plan) -> None:
    """Refuse a plan whose re-integration misses its final state (VerificationError)."""
    v = plan.verification
    if not v:
        raise VerificationError("the plan carries no re-integration check (verification)")
    pos, ang = v.get("final_error_pos_m"), v.get("final_error_ang_rad")
    max_pos, max_ang = v.get("max_error_pos_m"), v.get("max_error_ang_rad")
    if None in (pos, ang, max_pos, max_ang):
        raise VerificationError("the plan's verification lacks its errors or limits")
    if not (pos <= max_pos and ang <= max_ang):  # also catches NaN
        raise VerificationError(
            f"re-integrated inputs miss the planned final state by {pos:.4g} m and "
            f"{ang:.4g} rad (limits {max_pos:g} m, {max_ang:g} rad): plan not written; "
            "use more nodes or RK4 substeps"
        )


def save_plan(plan: Plan, path: Path | str) -> Path:
    """Write the plan file; refuses (VerificationError) a plan that fails its check."""
    check_verification(plan)
    path = Path(path)
    text = json.dumps(plan.to_json(), indent=1, allow_nan=False)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text + "\n")
    tmp.replace(path)
    return path


def _array(data: dict, key: str, where: str, n: int | None) -> np.ndarray:
    value = data.get(key)
    if not isinstance(value, list):
        raise PlanFileError(f"{where}{key!r} is missing or not a list")
    if n is not None and len(value) != n:
        raise PlanFileError(f"{where}{key!r} has {len(value)} values, expected {n} (one per t)")
    for i, v in enumerate(value):
        if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
            raise PlanFileError(f"{where}{key!r}[{i}] = {v!r} is not a finite number")
    return np.asarray(value, dtype=float)


def plan_from_json(data: Any, where: str = "<plan>") -> Plan:
    """Validate a decoded plan file; errors name ``where`` and the field."""
    pre = f"{where}: field "
    if not isinstance(data, dict):
        raise PlanFileError(f"{where}: not a JSON object")
    if data.get("format") != FORMAT:
        raise PlanFileError(f"{pre}'format' = {data.get('format')!r}, expected {FORMAT!r}")
    t = _array(data, "t", pre, None)
    if len(t) < 2:
        raise PlanFileError(f"{pre}'t' needs at least 2 nodes, has {len(t)}")
    if abs(t[0]) > 1e-12 or np.any(np.diff(t) <= 0):
        raise PlanFileError(f"{pre}'t' must start at 0 and increase strictly")
    K = len(t)
    cols = []
    for group, names in (("state", STATE_NAMES), ("input", INPUT_NAMES)):
        sub = data.get(group)
        if not isinstance(sub, dict):
            raise PlanFileError(f"{pre}{group!r} is missing or not an object")
        unknown = sorted(set(sub) - set(names))
        if unknown:
            raise PlanFileError(f"{pre}{group!r} has unknown entries {unknown}")
        cols.append(np.column_stack([_array(sub, n, f"{pre}'{group}.", K) for n in names]))
    fn = _array(data, "F_N_per_mass", pre, K)
    params = data.get("params")
    if not isinstance(params, dict):
        raise PlanFileError(f"{pre}'params' is missing or not an object")
    for key in REQUIRED_PARAMS:
        v = params.get(key)
        if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v) or v <= 0:
            raise PlanFileError(f"{pre}'params.{key}' = {v!r} must be a positive number")
    if abs(params["T"] - t[-1]) > 1e-9 * max(1.0, t[-1]):
        raise PlanFileError(f"{pre}'params.T' = {params['T']!r} differs from the last t {t[-1]!r}")
    solver = data.get("solver")
    if not isinstance(solver, dict) or any(k not in solver for k in SOLVER_FIELDS):
        raise PlanFileError(f"{pre}'solver' must be an object with {', '.join(SOLVER_FIELDS)}")
    verification = data.get("verification", {})
    if not isinstance(verification, dict):
        raise PlanFileError(f"{pre}'verification' is not an object")
    return Plan(t, cols[0], cols[1], fn, params, solver, verification)


def load_plan(path: Path | str) -> Plan:
    """Read and validate a plan file (PlanFileError names the file and the field)."""
    path = Path(path)
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise PlanFileError(f"{path}: no such plan file") from None
    except OSError as exc:
        raise PlanFileError(f"{path}: cannot read: {exc.strerror}") from None
    try:
        data = json.loads(text)
    except json.JSONDecodeError as exc:
        raise PlanFileError(f"{path}: not valid JSON: {exc}") from None
    return plan_from_json(data, str(path))
