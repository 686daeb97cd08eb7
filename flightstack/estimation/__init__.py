"""Vehicle and pole state estimation from motion-capture frames (issue 5).

- :mod:`~flightstack.estimation.config`: ``EstimatorConfig``, the ``[estimator]`` table.
- :mod:`~flightstack.estimation.vehicle`: vehicle Kalman filter, ``/estimate/vehicle``.
- :mod:`~flightstack.estimation.pole_ekf`: the pole EKF (attached / free), ``/estimate/pole``.
- :mod:`~flightstack.estimation.prediction`: the pole's flight from the estimate.
- :mod:`~flightstack.estimation.estimator`: ``PoleVehicleEstimator``, what the loop uses.
- :mod:`~flightstack.estimation.frame_step`: its common frame and estimate as one
  compiled call each (``[estimator] jit``).
"""

import importlib
from typing import Any

# Loaded on first use (PEP 562): the configs import ``estimation.config``, and the
# estimator pulls in filterpy and scipy.stats (~2 s on a slow machine) that the
# commands which only read configs (check, analyze, plan) do not need.
_WHERE = {
    "EstimatorConfig": "config",
    "ATTACHED": "estimator",
    "FREE": "estimator",
    "Divergence": "estimator",
    "EstimatorEvent": "estimator",
    "PoleVehicleEstimator": "estimator",
    "TOPIC_POLE": "pole_ekf",
    "PoleEstimate": "pole_ekf",
    "PoleEstimateMsg": "pole_ekf",
    "PolePrediction": "prediction",
    "predict_pole": "prediction",
    "TOPIC_VEHICLE": "vehicle",
    "VehicleEstimate": "vehicle",
    "VehicleEstimateMsg": "vehicle",
}


def __getattr__(name: str) -> Any:
    module = _WHERE.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(f"{__name__}.{module}"), name)
    globals()[name] = value
    return value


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
