"""State estimation: plant-to-model state maps (full state feedback), the estimator
protocol, an extended Kalman filter and a moving horizon estimator (output feedback),
bias removal on augmented models and an observability monitor."""

from lionmpc.estimation.augment import (
    AugmentedEstimator,
    AugmentedModel,
    output_disturbance,
    p2d_voltage_estimator,
    parameter_augmentation,
)
from lionmpc.estimation.base import Estimator, NISCheck, nis, nis_consistency
from lionmpc.estimation.ekf import ExtendedKalmanFilter
from lionmpc.estimation.mhe import MovingHorizonEstimator
from lionmpc.estimation.observability import ObservabilityMonitor, p2d_soc_direction
from lionmpc.estimation.state_map import P2DStateMap

__all__ = ["AugmentedEstimator", "AugmentedModel", "Estimator", "ExtendedKalmanFilter",
           "MovingHorizonEstimator", "NISCheck", "ObservabilityMonitor", "P2DStateMap", "nis",
           "nis_consistency", "output_disturbance", "p2d_soc_direction",
           "p2d_voltage_estimator", "parameter_augmentation"]
