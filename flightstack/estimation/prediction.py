"""Where the estimated pole goes: apex, tip crossing and landing, with drag.

A thin layer over :func:`planner.flight.predict_flight` (free flight (23)-(25)
with the drag of (10)-(15), fixed-step RK4 with events refined inside the step)
that turns its times, relative to the state, into absolute times on the
estimator's clock. The estimator recomputes it at ``prediction_rate`` (50 Hz by
default, as the seed's catch point was) while the pole is in free flight.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from planner.config import PoleConfig
from planner.flight import FlightPrediction, predict_flight


@dataclass(frozen=True)
class PolePrediction:
    """One prediction from the estimate at ``t``; all ``*_time`` are absolute (s)."""

    t: float
    tip_height: float | None
    flight: FlightPrediction

    @property
    def apex_time(self) -> float:
        return self.t + self.flight.apex_time

    @property
    def apex_position(self) -> np.ndarray:
        return self.flight.apex_position

    @property
    def tip_time(self) -> float | None:
        ft = self.flight.tip_time
        return None if ft is None else self.t + ft

    @property
    def tip_position(self) -> np.ndarray | None:
        """Where the lower tip crosses ``tip_height`` (None if it does not)."""
        return self.flight.tip_position

    @property
    def landing_time(self) -> float | None:
        ft = self.flight.landing_time
        return None if ft is None else self.t + ft

    @property
    def landing_position(self) -> np.ndarray | None:
        return self.flight.landing_position


def predict_pole(
    t: float,
    s_p: np.ndarray,
    pole: PoleConfig,
    tip_height: float | None,
    ground: float = 0.0,
    horizon: float = 3.0,
    stop_at_tip: bool = False,
) -> PolePrediction:
    """Predict the flight of the pole whose state at time ``t`` is ``s_p`` (24)
    (``stop_at_tip``: up to the tip's crossing only, see :func:`predict_flight`)."""
    flight = predict_flight(
        s_p, pole, tip_height=tip_height, ground=ground, tip="lower", max_time=horizon,
        stop_at_tip=stop_at_tip,
    )  # fmt: skip
    return PolePrediction(t=t, tip_height=tip_height, flight=flight)
