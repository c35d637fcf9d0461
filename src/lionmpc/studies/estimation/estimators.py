"""The study's estimators by name, and a recorder of what they report each sample.

``make_estimator(kind, bias, ...)`` builds ``"ekf"``
(:class:`~lionmpc.estimation.ekf.ExtendedKalmanFilter`) or ``"mhe"``
(:class:`lionmpc.estimation.mhe.MovingHorizonEstimator`), on the controller's model,
measuring the cell voltage, from a rested cell at the guessed SOC, with the SOC-direction
covariances of :mod:`.config`, through
:func:`lionmpc.estimation.augment.p2d_voltage_estimator` (the one construction: also
used by ``lionmpc charge --feedback ekf|mhe``; it attaches the SOC observability
monitor). A kind whose module is not installed is not :func:`available` (the study
skips it and says so).

:mod:`lionmpc.estimation.augment` gives the bias removal: ``"parameters"`` (joint
estimation of ``Ds_p`` and ``k_p`` as log factors) or ``"disturbance"`` (a voltage bias
state), the inner estimator running on the augmented model and the controller getting
the physical state.

:class:`Tracked` forwards the closed loop's calls to the estimator and keeps its
:meth:`diagnostics` per sample (innovation, NIS, estimated parameters, ...).
"""

from __future__ import annotations

import importlib
from typing import Any

import casadi as ca
import numpy as np

from lionmpc.models.p2d import P2DCell
from lionmpc.studies.estimation.config import (
    EKF_ITERATIONS,
    MHE_N,
    P0_FLOOR,
    Q_FLOOR,
    Q_SOC,
    SIGMA_SOC,
    EstimationStudy,
)

#: the module and class of each estimator kind
KINDS = {"ekf": ("lionmpc.estimation.ekf", "ExtendedKalmanFilter"),
         "mhe": ("lionmpc.estimation.mhe", "MovingHorizonEstimator")}
NO_BIAS = "none"
AUGMENT = "lionmpc.estimation.augment"


def _module(name: str) -> Any:
    try:
        return importlib.import_module(name)
    except ImportError:
        return None


def available(kind: str) -> bool:
    """Whether the estimator ``kind`` can be built here."""
    mod = _module(KINDS[kind][0])
    return mod is not None and hasattr(mod, KINDS[kind][1])


def bias_kinds() -> tuple[str, ...]:
    """The bias-removal kinds that can be built here: ``"none"`` and those of
    :mod:`lionmpc.estimation.augment` (its ``BIAS_KINDS``, when that module exists)."""
    mod = _module(AUGMENT)
    kinds = tuple(getattr(mod, "BIAS_KINDS", ())) if mod is not None else ()
    return (NO_BIAS, *kinds)


def covariances(cell: P2DCell, soc_guess: float, sigma_soc: float = SIGMA_SOC,
                q_soc: float = Q_SOC, p0_floor: float = P0_FLOOR, q_floor: float = Q_FLOOR
                ) -> tuple[np.ndarray, np.ndarray]:
    """``(P0, Q_w)`` along the SOC direction ``d`` at the guess (see :mod:`.config`;
    ``d`` from :func:`lionmpc.estimation.observability.p2d_soc_direction`):
    ``P0 = sigma_soc^2 d d' + p0_floor I``, ``Q_w = q_soc d d' + q_floor I``."""
    from lionmpc.estimation.observability import p2d_soc_direction

    d = p2d_soc_direction(cell, soc_guess)
    eye = np.eye(d.size)
    return (sigma_soc**2 * np.outer(d, d) + p0_floor * eye,
            q_soc * np.outer(d, d) + q_floor * eye)


def make_estimator(kind: str, bias: str, model_cell: P2DCell, dt: float, soc_guess: float,
                   v_noise: float, sigma_soc: float = SIGMA_SOC, q_soc: float = Q_SOC,
                   p0_floor: float = P0_FLOOR, q_floor: float = Q_FLOOR,
                   mhe_N: int = MHE_N, ekf_iterations: int = EKF_ITERATIONS) -> Any:
    """The estimator ``kind`` with bias removal ``bias`` on ``model_cell``'s DAE sampled
    every ``dt`` [s], measuring the voltage (``R_v = v_noise^2`` [V^2]), from a rested
    cell at ``soc_guess`` [%]: built by
    :func:`lionmpc.estimation.augment.p2d_voltage_estimator` (one set-up: its priors of
    the extra states, the conserved lithium inventory as a pseudo-measurement, the
    :class:`~lionmpc.estimation.observability.ObservabilityMonitor` of the SOC, whose
    diagnostics the loop writes as ``Estimator ...`` columns) with
    ``P0 = p0_floor I + sigma_soc^2 d d'``, ``Q_w = q_floor I + q_soc d d'``;
    ``ValueError`` naming the kind when it is unknown or not installed."""
    if kind not in KINDS:
        raise ValueError(f"estimator kind must be one of {', '.join(KINDS)}, got {kind!r}")
    if not available(kind):
        raise ValueError(f"estimator kind {kind!r} is not available ({KINDS[kind][0]} "
                         "is not installed in this version)")
    if bias not in bias_kinds():
        raise ValueError(f"bias removal must be one of {', '.join(bias_kinds())}, got "
                         f"{bias!r}")
    if not (np.isfinite(v_noise) and v_noise > 0):
        raise ValueError(f"v_noise must be > 0 V (the filter's R_v), got {v_noise!r}")
    return _module(AUGMENT).p2d_voltage_estimator(
        model_cell, float(dt), float(soc_guess), float(v_noise) ** 2,
        bias=None if bias == NO_BIAS else bias, Q_w=float(q_floor), P0=float(p0_floor),
        soc_std=float(sigma_soc), q_soc=float(q_soc), estimator=kind,
        iterations=int(ekf_iterations), mhe_N=int(mhe_N))


def study_estimator(kind: str, bias: str, model_cell: P2DCell, study: EstimationStudy,
                    soc_guess: float) -> Any:
    """:func:`make_estimator` with the settings of ``study``."""
    return make_estimator(kind, bias, model_cell, study.p2d.dt, soc_guess, study.v_noise,
                          study.sigma_soc, study.q_soc, study.p0_floor, study.q_floor,
                          study.mhe_N, study.ekf_iterations)


class Tracked:
    """An estimator whose :meth:`diagnostics` are kept after every :meth:`observe`
    (``rows``: one dict per sample); everything else is forwarded. The SOC standard
    deviation of the estimate, ``sqrt(g P g')`` with ``g = dSOC/dx``, is added as
    ``"SOC std [%]"`` where the estimator has a ``covariance``."""

    def __init__(self, inner: Any, model_cell: P2DCell) -> None:
        self.inner = inner
        self.rows: list[dict[str, float]] = []
        dae = model_cell.dae
        g = ca.Function("dsoc_dx", [dae.x, dae.z, dae.u],
                        [ca.jacobian(dae.outputs["SOC"], dae.x)])
        self._g = g
        self._nx = dae.nx
        #: labels of the estimated parameters/disturbances (bias removal), else empty
        self.parameter_labels: list[str] = list(getattr(inner, "parameters", None) or {})

    def observe(self, y_outputs: Any, u_prev: Any) -> tuple[np.ndarray, np.ndarray]:
        x, z = self.inner.observe(y_outputs, u_prev)
        row: dict[str, float] = {}
        diag = getattr(self.inner, "diagnostics", None)
        if callable(diag):
            row.update({str(k): v for k, v in diag().items()})
        else:  # an estimator without diagnostics(): its innovation history (the EKF's)
            innov = getattr(self.inner, "innovations", None)
            row["innovation V"] = float(innov[-1][0]) if innov else float("nan")
            row["NIS"] = float("nan")
        P = getattr(self.inner, "covariance", None)
        if P is None:
            P = getattr(self.inner, "P", None)
        if P is not None:
            P = np.asarray(P, dtype=float)
            g = np.asarray(self._g(x[: self._nx], z, np.ravel(u_prev))).ravel()
            if P.shape == (g.size, g.size):
                row["SOC std [%]"] = float(np.sqrt(max(g @ P @ g, 0.0)))
        self.rows.append(row)
        return x, z

    def get_state(self) -> dict[str, Any]:
        return self.inner.get_state()

    def set_state(self, state: dict[str, Any]) -> None:
        self.inner.set_state(state)

    def __getattr__(self, name: str) -> Any:  # covariance, diagnostics, ... of the inner
        if name == "inner":
            raise AttributeError(name)
        return getattr(self.inner, name)
