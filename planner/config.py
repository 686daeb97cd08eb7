"""Configuration files: one declarative spec per file, validated at load time.

Every field is declared once, PX4-parameter style, as a dataclass field made by
:func:`param` (default, unit, allowed range, description, source). A TOML file
only overrides defaults; an unknown key, a wrong type or an out-of-range value
raises :class:`ConfigError` with one line naming the file, the field, the value
and what is allowed. Tables in a TOML file map to nested spec dataclasses.

The specs of the planner's own files (vehicle, pole, throw) live here; other
parts declare theirs with the same :func:`param` and load them with
:func:`load_spec` (``sitl/config.py``, ``flightstack/config.py``).
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeVar

from planner.errors import ConfigError

T = TypeVar("T")

#: Directory of the default configuration files shipped with the repository.
DEFAULT_CONFIG_DIR = Path(__file__).resolve().parent.parent / "configs"


def param(
    default: Any,
    *,
    unit: str,
    doc: str,
    lo: float | None = None,
    hi: float | None = None,
    choices: tuple[str, ...] | None = None,
    source: str = "",
) -> Any:
    """Declare one configuration field (unit, closed range [lo, hi], documentation)."""
    meta = {"unit": unit, "doc": doc, "lo": lo, "hi": hi, "choices": choices, "source": source}
    if isinstance(default, list | tuple):
        return field(default_factory=lambda: tuple(default), metadata=meta)
    return field(default=default, metadata=meta)


def section(cls: type[T]) -> T:
    """Declare a nested table whose fields all take their defaults."""
    return field(default_factory=cls)


def _range_text(meta: dict) -> str:
    if meta.get("choices"):
        return "one of " + ", ".join(repr(c) for c in meta["choices"])
    lo, hi = meta.get("lo"), meta.get("hi")
    unit = f" {meta['unit']}" if meta.get("unit") and meta["unit"] != "-" else ""
    if lo is not None and hi is not None:
        return f"[{lo:g}, {hi:g}]{unit}"
    if lo is not None:
        return f">= {lo:g}{unit}"
    if hi is not None:
        return f"<= {hi:g}{unit}"
    return "any value"


def _check_scalar(value: Any, ftype: Any, meta: dict, where: str) -> Any:
    allowed = _range_text(meta)
    if ftype is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{where} = {value!r} must be true or false")
        return value
    if ftype is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where} = {value!r} must be a string, {allowed}")
        if meta.get("choices") and value not in meta["choices"]:
            raise ConfigError(f"{where} = {value!r} is not allowed: {allowed}")
        return value
    if ftype in (int, float):
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(f"{where} = {value!r} must be a number, {allowed}")
        if ftype is int and not isinstance(value, int):
            raise ConfigError(f"{where} = {value!r} must be an integer, {allowed}")
        if not math.isfinite(value):
            raise ConfigError(f"{where} = {value!r} must be finite, {allowed}")
        lo, hi = meta.get("lo"), meta.get("hi")
        if (lo is not None and value < lo) or (hi is not None and value > hi):
            raise ConfigError(f"{where} = {value!r} is outside the allowed range {allowed}")
        return ftype(value)
    raise TypeError(f"unsupported config field type {ftype!r} at {where}")


def build_spec(cls: type[T], data: dict, where: str) -> T:
    """Build spec ``cls`` from parsed TOML ``data``; ``where`` prefixes every error."""
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    for key in data:
        if key not in names:
            known = ", ".join(sorted(names))
            raise ConfigError(f"{where}: unknown field {key!r} (known fields: {known})")
    kwargs = {}
    for f in dataclasses.fields(cls):
        if f.name not in data:
            continue
        value, ftype, fwhere = data[f.name], hints[f.name], f"{where}: field {f.name!r}"
        if dataclasses.is_dataclass(ftype):
            if not isinstance(value, dict):
                raise ConfigError(f"{fwhere} must be a table [{f.name}]")
            kwargs[f.name] = build_spec(ftype, value, f"{where} [{f.name}]")
        elif typing.get_origin(ftype) is tuple and dataclasses.is_dataclass(
            typing.get_args(ftype)[0]
        ):  # an array of tables, [[name]]
            etype = typing.get_args(ftype)[0]
            if not isinstance(value, list) or not all(isinstance(e, dict) for e in value):
                raise ConfigError(f"{fwhere} must be a list of [[{f.name}]] tables")
            kwargs[f.name] = tuple(
                build_spec(etype, e, f"{where} [[{f.name}]] #{i + 1}") for i, e in enumerate(value)
            )
        elif typing.get_origin(ftype) is tuple:
            (etype, *_rest) = typing.get_args(ftype)
            default = f.default_factory()  # type: ignore[misc]
            if not isinstance(value, list) or len(value) != len(default):
                raise ConfigError(f"{fwhere} = {value!r} must be a list of {len(default)} numbers")
            kwargs[f.name] = tuple(
                _check_scalar(v, etype, f.metadata, f"{fwhere}[{i}]") for i, v in enumerate(value)
            )
        else:
            kwargs[f.name] = _check_scalar(value, ftype, f.metadata, fwhere)
    obj = cls(**kwargs)
    check = getattr(obj, "validate", None)
    if check is not None:
        try:
            check()
        except ConfigError as exc:
            raise ConfigError(f"{where}: {exc}") from None
    return obj


def read_toml(path: Path | str) -> dict:
    """Parse a TOML file; a missing or malformed file is a one-line ConfigError."""
    path = Path(path)
    try:
        with path.open("rb") as fh:
            return tomllib.load(fh)
    except FileNotFoundError:
        raise ConfigError(f"{path}: no such config file") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML: {exc}") from None


def load_spec(cls: type[T], path: Path | str | None, overrides: dict | None = None) -> T:
    """Load ``path`` (TOML) into spec ``cls``; ``None`` gives the defaults.

    ``overrides`` (same shape as the file) are applied on top, e.g. from flags.
    """
    data = read_toml(path) if path is not None else {}
    where = str(path) if path is not None else "<defaults>"
    if overrides:
        data = merge_tables(data, overrides)
        where += " (with command-line overrides)"
    return build_spec(cls, data, where)


def merge_tables(base: dict, over: dict) -> dict:
    """``over`` laid on ``base``, table by table."""
    out = dict(base)
    for key, value in over.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = merge_tables(out[key], value)
        else:
            out[key] = value
    return out


def to_dict(obj: Any) -> dict:
    """The resolved config as plain data (for logs and plan files)."""
    return dataclasses.asdict(obj)


def resolve_file(config: Path | str | None, name: str) -> Path | None:
    """Find ``name`` (e.g. ``"pole.toml"``) from a ``--config DIR|FILE`` argument.

    A directory is searched for ``name``; a file is used only if its name is
    ``name`` (so ``--config my/pole.toml`` overrides the pole and keeps the other
    defaults). Without ``--config`` the repository's ``configs/`` is used.
    """
    if config is None:
        candidate = DEFAULT_CONFIG_DIR / name
        return candidate if candidate.exists() else None
    config = Path(config)
    if config.is_dir():
        candidate = config / name
        if candidate.exists():
            return candidate
        default = DEFAULT_CONFIG_DIR / name
        return default if default.exists() else None
    if not config.exists():
        raise ConfigError(f"{config}: no such config file or directory")
    if config.name == name:
        return config
    default = DEFAULT_CONFIG_DIR / name
    return default if default.exists() else None


# --------------------------------------------------------------------------- vehicle


@dataclass(frozen=True)
class VehicleConfig:
    """``vehicle.toml``: input bounds, inner-loop model and thrust mapping."""

    mass: float = param(
        0.5, unit="kg", lo=0.05, hi=50.0, doc="vehicle mass", source="FMA Hummingbird-class quad"
    )
    a_q_min: float = param(
        1.0, unit="m/s^2", lo=0.0, hi=9.0, doc="lower bound of mass-normalised thrust a_q"
    )
    a_q_max: float = param(
        20.0, unit="m/s^2", lo=10.0, hi=60.0, doc="upper bound of mass-normalised thrust a_q"
    )
    omega_max: float = param(
        10.0, unit="rad/s", lo=0.5, hi=30.0, doc="bound on each body-rate component |Omega_i|"
    )
    rate_tau: float = param(
        0.02, unit="s", lo=0.0, hi=0.2, doc="body-rate loop first-order time constant"
    )
    thrust_tau: float = param(
        0.02, unit="s", lo=0.0, hi=0.2, doc="collective-thrust first-order time constant"
    )
    ang_accel_max: float = param(
        200.0, unit="rad/s^2", lo=10.0, hi=2000.0, doc="angular acceleration limit"
    )
    thrust_full: float = param(
        22.0,
        unit="m/s^2",
        lo=10.0,
        hi=80.0,
        doc="mass-normalised thrust at normalised thrust 1 (must cover a_q_max)",
    )
    thrust_curve: float = param(
        0.3,
        unit="-",
        lo=0.0,
        hi=1.0,
        doc="thrust curve shape k: a_q = thrust_full * (k u^2 + (1-k) u), as PX4 THR_MDL_FAC",
    )

    def validate(self) -> None:
        if self.a_q_min >= self.a_q_max:
            raise ConfigError(f"a_q_min = {self.a_q_min} must be below a_q_max = {self.a_q_max}")
        if self.thrust_full < self.a_q_max:
            raise ConfigError(
                f"thrust_full = {self.thrust_full} m/s^2 cannot reach a_q_max = {self.a_q_max}"
            )

    def thrust_to_accel(self, u):
        """Normalised thrust u in [0, 1] to mass-normalised thrust a_q (m/s^2)."""
        k = self.thrust_curve
        return self.thrust_full * (k * u * u + (1.0 - k) * u)

    def accel_to_thrust(self, a_q):
        """Inverse of :meth:`thrust_to_accel`; a_q is clipped to what u in [0, 1] reaches."""
        import numpy as np

        if isinstance(a_q, float | int):
            # One setpoint: the same arithmetic on floats (numpy on a scalar is ~8 us of
            # the loop's send path; NaN passes through as with np.clip).
            a = min(max(float(a_q), 0.0), self.thrust_full) / self.thrust_full
            k = self.thrust_curve
            if k < 1e-9:
                return a
            return (-(1.0 - k) + math.sqrt((1.0 - k) ** 2 + 4.0 * k * a)) / (2.0 * k)
        a = np.clip(np.asarray(a_q, dtype=float), 0.0, self.thrust_full) / self.thrust_full
        k = self.thrust_curve
        if k < 1e-9:
            u = a
        else:
            u = (-(1.0 - k) + np.sqrt((1.0 - k) ** 2 + 4.0 * k * a)) / (2.0 * k)
        return float(u) if np.ndim(u) == 0 else u

    @property
    def hover_thrust(self) -> float:
        """Normalised hover thrust (PX4's MPC_THR_HOVER) implied by the mapping."""
        from planner.models import G

        return self.accel_to_thrust(G)


# --------------------------------------------------------------------------- pole


@dataclass(frozen=True)
class PoleConfig:
    """``pole.toml``: geometry, mass and drag of the pole."""

    L: float = param(
        0.62,
        unit="m",
        lo=0.05,
        hi=3.0,
        doc="half-length of the pole (centre of mass to either tip)",
        source="F_N(s_T, u_T) = 0 with the seed's Fig. 5 numbers, eq. (64)",
    )
    mass: float = param(
        0.02, unit="kg", lo=0.001, hi=2.0, doc="pole mass", source="< 5 % of the vehicle (FMA)"
    )
    c_z: float = param(
        2.0e-4,
        unit="N s^2/m^3",
        lo=0.0,
        hi=1.0,
        doc="axial drag per unit length, eq. (10)",
        source="skin friction 1/2 rho C_f pi D, C_f = 0.0085, D = 10 mm",
    )
    c_xy: float = param(
        7.2e-3,
        unit="N s^2/m^3",
        lo=0.0,
        hi=1.0,
        doc="cross-flow drag per unit length, eq. (11)",
        source="1/2 rho C_d D, rho = 1.2 kg/m^3, C_d = 1.2 (cylinder), D = 10 mm",
    )
    c_rot: float = param(
        7.2e-3,
        unit="N s^2/m^3",
        lo=0.0,
        hi=1.0,
        doc="drag torque coefficient, eq. (15)",
        source="the cross-flow drag distribution that makes (11) makes the torque: c_rot = c_xy",
    )
    cup_tilt_limit: float = param(
        0.873,
        unit="rad",
        lo=0.1,
        hi=1.5,
        doc="tilt from the vertical beyond which the pole falls off its cup (50 deg)",
        source="Hehn & D'Andrea 2011",
    )

    @property
    def inertia(self) -> float:
        """Theta = m_p L^2 / 3, eq. (1)."""
        return self.mass * self.L**2 / 3.0


# --------------------------------------------------------------------------- throw


@dataclass(frozen=True)
class ThrowWeights:
    alpha: float = param(1.5, unit="1/rad^2", lo=0.0, hi=1e4, doc="weight of alpha^2, eq. (65)")
    a_q: float = param(1.0, unit="s^4/m^2", lo=0.0, hi=1e4, doc="weight of (a_q - g)^2")
    omega_y: float = param(8.0, unit="s^2/rad^2", lo=0.0, hi=1e4, doc="weight of Omega_y^2")


@dataclass(frozen=True)
class ThrowConfig:
    """``throw.toml``: the throw problem (65) of the seed, Fig. 5."""

    T: float = param(2.5, unit="s", lo=0.2, hi=20.0, doc="maneuver duration")
    nodes: int = param(100, unit="-", lo=10, hi=2000, doc="number of time intervals")
    substeps: int = param(
        1,
        unit="-",
        lo=1,
        hi=16,
        doc="RK4 substeps per interval of the multiple-shooting transcription",
        source="1 meets the 1 cm / 0.01 rad re-integration check at 100 nodes (planner/throw.py)",
    )
    s_T: tuple[float, ...] = param(
        (1.5, 2.0, 0.3, 5.5, -0.48, 0.48, 2.5),
        unit="m, m, m/s, m/s, rad, rad, rad/s",
        doc="final state (x_q, z_q, vx_q, vz_q, theta, alpha, alpha_dot)",
        source="seed Fig. 5",
    )
    u_T: tuple[float, ...] = param(
        (4.48, 2.5), unit="m/s^2, rad/s", doc="final input (a_q, Omega_y)", source="seed Fig. 5"
    )
    F_N_tol: float = param(
        0.05,
        unit="m/s^2",
        lo=0.0,
        hi=5.0,
        doc="tolerance on |F_N(s_T, u_T)| / m_p for the design condition F_N = 0",
    )
    max_final_error_pos: float = param(
        0.01, unit="m", lo=1e-5, hi=1.0, doc="re-integration: largest position error at T"
    )
    start_height: float = param(
        2.0,
        unit="m",
        lo=0.0,
        hi=50.0,
        doc="height above the floor where the throw starts (the balance hover point); "
        "the plan is relative to it, the landing of the pole is predicted on the floor",
    )
    max_final_error_ang: float = param(
        0.01, unit="rad", lo=1e-5, hi=1.0, doc="re-integration: largest angle error at T"
    )
    input_lag: bool = param(
        True,
        unit="-",
        doc="plan within what the vehicle's inner loop can follow: the commands that make "
        "the lagged thrust and rates (thrust_tau, rate_tau) fly the plan stay within the "
        "input bounds, and |dOmega_y/dt| <= ang_accel_max; false: the seed's problem "
        "(65) alone, whose end asks for more than a 20 ms inner loop can do",
        source="vehicle.toml inner-loop model (Hehn & D'Andrea 2011)",
    )
    weights: ThrowWeights = section(ThrowWeights)


@dataclass(frozen=True)
class PlannerConfigs:
    """The three files the planner reads."""

    vehicle: VehicleConfig
    pole: PoleConfig
    throw: ThrowConfig


def load_planner_configs(config: Path | str | None = None) -> PlannerConfigs:
    """Load vehicle.toml, pole.toml and throw.toml from ``--config DIR|FILE``."""
    return PlannerConfigs(
        vehicle=load_spec(VehicleConfig, resolve_file(config, "vehicle.toml")),
        pole=load_spec(PoleConfig, resolve_file(config, "pole.toml")),
        throw=load_spec(ThrowConfig, resolve_file(config, "throw.toml")),
    )
