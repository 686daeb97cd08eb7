"""The vehicle's parameters, served over the MAVLink parameter protocol.

A small PX4-named table: PARAM_REQUEST_LIST streams all of them, PARAM_REQUEST_READ
answers one (by name or index), PARAM_SET changes one and answers with the new
value. Integers travel byte-wise in the float field, as PX4 does (the autopilot
announces MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE).
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass

from pymavlink.dialects.v20 import common as mav

REAL32 = mav.MAV_PARAM_TYPE_REAL32
INT32 = mav.MAV_PARAM_TYPE_INT32


@dataclass
class Param:
    name: str
    value: float | int
    ptype: int
    lo: float
    hi: float
    read_only: bool = False


class ParamTable:
    """Named parameters with ranges; the autopilot reads them live."""

    def __init__(self, params: list[Param]) -> None:
        self._params = {p.name: p for p in params}
        self._order = [p.name for p in params]
        self.rejected = 0

    def __getitem__(self, name: str) -> float | int:
        return self._params[name].value

    def __contains__(self, name: str) -> bool:
        return name in self._params

    def __len__(self) -> int:
        return len(self._order)

    def names(self) -> list[str]:
        return list(self._order)

    def index(self, name: str) -> int:
        return self._order.index(name)

    def by_index(self, i: int) -> Param | None:
        return self._params[self._order[i]] if 0 <= i < len(self._order) else None

    def get(self, name: str) -> Param | None:
        return self._params.get(name)

    def set(self, name: str, wire_value: float, ptype: int) -> Param | None:
        """Apply a PARAM_SET; ``None`` if unknown, wrong type, out of range or read-only."""
        p = self._params.get(name)
        if p is None or p.read_only:
            self.rejected += 1
            return None
        if p.ptype == REAL32:
            if ptype != REAL32 or not math.isfinite(wire_value):
                self.rejected += 1
                return None
            value: float | int = float(wire_value)
        else:
            if ptype not in (INT32, mav.MAV_PARAM_TYPE_UINT8, mav.MAV_PARAM_TYPE_INT8,
                             mav.MAV_PARAM_TYPE_UINT16, mav.MAV_PARAM_TYPE_INT16,
                             mav.MAV_PARAM_TYPE_UINT32):  # fmt: skip
                self.rejected += 1
                return None
            value = decode_int(wire_value)
        if not (p.lo <= value <= p.hi):
            self.rejected += 1
            return None
        p.value = value
        return p

    def wire_value(self, p: Param) -> float:
        return float(p.value) if p.ptype == REAL32 else encode_int(int(p.value))


def encode_int(value: int) -> float:
    """An int32 carried byte-wise in a float32 field."""
    return struct.unpack("<f", struct.pack("<i", value))[0]


def decode_int(wire_value: float) -> int:
    return struct.unpack("<i", struct.pack("<f", wire_value))[0]


def default_params(
    *, sysid: int, com_of_loss_t: float, loss_action: str, hover_thrust: float
) -> ParamTable:
    """The parameters of one vehicle, seeded from the configs."""
    return ParamTable(
        [
            Param("COM_OF_LOSS_T", float(com_of_loss_t), REAL32, 0.1, 60.0),
            # PX4: 0 Land, 1 Hold (2 Return is not emulated)
            Param("COM_OBL_ACT", 1 if loss_action == "hold" else 0, INT32, 0, 1),
            Param("MPC_THR_HOVER", float(hover_thrust), REAL32, 0.1, 0.9, read_only=True),
            Param("MAV_SYS_ID", int(sysid), INT32, 1, 255, read_only=True),
            Param("MAV_TYPE", int(mav.MAV_TYPE_QUADROTOR), INT32, 0, 255, read_only=True),
            Param("SYS_AUTOSTART", 10016, INT32, 0, 99999999, read_only=True),
        ]
    )
