"""State estimation: plant-to-model state maps (full state feedback) and an extended
Kalman filter (output feedback)."""

from lionmpc.estimation.ekf import ExtendedKalmanFilter
from lionmpc.estimation.mhe import MovingHorizonEstimator
from lionmpc.estimation.state_map import P2DStateMap

__all__ = ["ExtendedKalmanFilter", "MovingHorizonEstimator", "P2DStateMap"]
