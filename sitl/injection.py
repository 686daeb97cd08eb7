"""Scheduled fault injections (HELPERS.md "Fault injection in the SITL").

Entries come from ``[[inject]]`` tables of ``sitl.toml`` and from
``--inject KIND@T[:DUR[:VALUE]]`` flags; ``T`` counts sim seconds from the moment
the first vehicle enters OFFBOARD. Kinds: ``link_loss`` (MAVLink both ways, DUR s),
``mocap_silence`` (DUR s), ``pole_push`` (adds VALUE rad/s to the pole's tilt rate
about y, instantaneous), ``mocap_offset`` (pole body reported VALUE m off in x for
DUR s), ``thrust_loss`` (real thrust scaled by VALUE for DUR s), ``pilot_takeover``
(a safety pilot's RC switch to PX4 main mode VALUE, POSCTL by default: the vehicle
flies the autopilot's own controller; after DUR s the pilot lands it, AUTO.LAND),
``kill`` (the kill switch: disarmed where it is, instantaneous), ``gcs_hold`` (a ground
station's Hold: AUTO.LOITER, as MAV_CMD_NAV_LOITER_UNLIM asks, instantaneous).

:class:`InjectionSchedule` only decides *when*; the server applies the actions and
logs each start and end as an ``/events`` entry.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from planner.errors import ConfigError
from sitl.config import INJECT_DEFAULT_VALUE, INJECT_KINDS, InjectConfig

INSTANT_KINDS = ("pole_push", "kill", "gcs_hold")
VALUELESS_KINDS = ("link_loss", "mocap_silence", "kill", "gcs_hold")


def parse_inject(spec: str) -> dict:
    """``KIND@T[:DUR[:VALUE]]`` -> an ``[[inject]]`` table (validated later by the config)."""
    kind, at, rest = spec.partition("@")
    if not at or kind not in INJECT_KINDS:
        raise ConfigError(
            f"--inject {spec!r}: expected KIND@T[:DUR[:VALUE]] with KIND one of "
            + ", ".join(INJECT_KINDS)
        )
    parts = rest.split(":")
    if not 1 <= len(parts) <= 3:
        raise ConfigError(f"--inject {spec!r}: expected KIND@T[:DUR[:VALUE]]")
    names = ("t", "dur", "value")
    out: dict = {"kind": kind}
    for name, text in zip(names, parts, strict=False):
        try:
            out[name] = float(text)
        except ValueError:
            raise ConfigError(f"--inject {spec!r}: {name} = {text!r} is not a number") from None
    return out


@dataclass
class Action:
    """One thing to do now: ``phase`` is "start" or "end" of ``inject``."""

    phase: str
    inject: InjectConfig
    value: float

    @property
    def text(self) -> str:
        i = self.inject
        if self.phase == "end":
            return f"injection {i.kind} ended (vehicle {i.vehicle})"
        dur = "" if i.kind in INSTANT_KINDS else f" for {i.dur:g} s"
        value = "" if i.kind in VALUELESS_KINDS else f" value {self.value:g}"
        return f"injection {i.kind}{value}{dur} (vehicle {i.vehicle})"


class InjectionSchedule:
    """Start and end times of every injection, relative to the first OFFBOARD entry."""

    def __init__(self, injections: tuple[InjectConfig, ...] | list[InjectConfig]) -> None:
        self._items = sorted(injections, key=lambda i: i.t)
        self._started = [False] * len(self._items)
        self._ended = [False] * len(self._items)

    def __len__(self) -> int:
        return len(self._items)

    def any_due(self, t: float, t_offboard: float | None) -> bool:
        """Whether :meth:`due` at ``t`` would return anything (no side effects); the
        schedule is monotone, so False also means nothing is due before ``t``."""
        if t_offboard is None:
            return False
        rel = t - t_offboard + 1e-9
        for k, inj in enumerate(self._items):
            if not self._started[k]:
                if rel >= inj.t:
                    return True
            elif not self._ended[k] and rel >= inj.t + inj.dur:
                return True
        return False

    def due(self, t: float, t_offboard: float | None) -> list[Action]:
        """Actions due at sim time ``t``; nothing before the first OFFBOARD entry."""
        if t_offboard is None:
            return []
        rel = t - t_offboard + 1e-9
        out = []
        for k, inj in enumerate(self._items):
            value = inj.value if not math.isnan(inj.value) else INJECT_DEFAULT_VALUE[inj.kind]
            if not self._started[k] and rel >= inj.t:
                self._started[k] = True
                out.append(Action("start", inj, value))
                if inj.kind in INSTANT_KINDS:
                    self._ended[k] = True
            if self._started[k] and not self._ended[k] and rel >= inj.t + inj.dur:
                self._ended[k] = True
                out.append(Action("end", inj, value))
        return out
