"""State estimation: plant-to-model state maps (full state feedback), the estimator
protocol and an extended Kalman filter (output feedback)."""

from lionmpc.estimation.base import Estimator, NISCheck, nis, nis_consistency
from lionmpc.estimation.ekf import ExtendedKalmanFilter
from lionmpc.estimation.mhe import MovingHorizonEstimator
from lionmpc.estimation.state_map import P2DStateMap

__all__ = ["Estimator", "ExtendedKalmanFilter", "MovingHorizonEstimator", "NISCheck",
           "P2DStateMap", "nis", "nis_consistency"]
