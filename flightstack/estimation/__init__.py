"""Vehicle and pole state estimation from motion-capture frames (issue 5).

- :mod:`~flightstack.estimation.config`: ``EstimatorConfig``, the ``[estimator]`` table.
- :mod:`~flightstack.estimation.vehicle`: vehicle Kalman filter, ``/estimate/vehicle``.
- :mod:`~flightstack.estimation.pole_ekf`: the pole EKF (attached / free), ``/estimate/pole``.
- :mod:`~flightstack.estimation.prediction`: the pole's flight from the estimate.
- :mod:`~flightstack.estimation.estimator`: ``PoleVehicleEstimator``, what the loop uses.
- :mod:`~flightstack.estimation.frame_step`: its common frame and estimate as one
  compiled call each (``[estimator] jit``).
"""

from flightstack.estimation.config import EstimatorConfig
from flightstack.estimation.estimator import (
    ATTACHED,
    FREE,
    Divergence,
    EstimatorEvent,
    PoleVehicleEstimator,
)
from flightstack.estimation.pole_ekf import TOPIC_POLE, PoleEstimate, PoleEstimateMsg
from flightstack.estimation.prediction import PolePrediction, predict_pole
from flightstack.estimation.vehicle import TOPIC_VEHICLE, VehicleEstimate, VehicleEstimateMsg

__all__ = [
    "ATTACHED",
    "FREE",
    "TOPIC_POLE",
    "TOPIC_VEHICLE",
    "Divergence",
    "EstimatorConfig",
    "EstimatorEvent",
    "PoleEstimate",
    "PoleEstimateMsg",
    "PolePrediction",
    "PoleVehicleEstimator",
    "VehicleEstimate",
    "VehicleEstimateMsg",
    "predict_pole",
]
