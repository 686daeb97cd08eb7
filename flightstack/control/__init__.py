"""Controllers of the offboard experiment: balance (LQR), throw (TVLQR), recovery.

Every controller maps a :class:`ControlState` to a saturated :class:`Command`
(mass-normalised thrust a_q and FLU body rates); none touches a socket.
"""

from flightstack.control.balance import BalanceController
from flightstack.control.recover import Quintic, RecoveryController, plan_recovery
from flightstack.control.state import Command, ControlState, InputLag, saturate
from flightstack.control.throw import ThrowController, plan_to_2d

__all__ = [
    "BalanceController",
    "Command",
    "ControlState",
    "InputLag",
    "Quintic",
    "RecoveryController",
    "ThrowController",
    "plan_recovery",
    "plan_to_2d",
    "saturate",
]
