"""The estimator protocol every output-feedback estimator of lionmpc follows (EKF, MHE,
the bias-removing wrappers), and a consistency check of its innovations.

The closed loop (:func:`~lionmpc.control.loop.run_closed_loop`) calls
``observe(y_outputs, u_prev)`` every sample and checkpoints ``get_state()``; the
controller gets the returned ``(x, z)``. :attr:`Estimator.covariance` is the covariance
of that differential-state estimate (``nx x nx``, model units), and
:meth:`Estimator.diagnostics` reports the last sample: ``"innovation <output name>"``
(measured minus predicted, output units) per measured output, ``"NIS"`` (the normalized
innovation squared ``nu' S^-1 nu``, ``S`` the innovation covariance), plus extras of the
estimator.

For a consistent filter (model, ``Q_w`` and ``R_v`` right) the NIS of each sample is
chi-square distributed with ``n_y`` degrees of freedom, so the sum over a window of ``N``
samples is chi-square with ``N n_y`` degrees of freedom: :func:`nis_consistency` checks
the window's mean NIS against the two-sided bounds of that distribution.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

import numpy as np

NIS_KEY = "NIS"
INNOVATION_PREFIX = "innovation "


def innovation_key(output: str) -> str:
    """The :meth:`Estimator.diagnostics` key of the innovation of ``output``."""
    return INNOVATION_PREFIX + output


@runtime_checkable
class Estimator(Protocol):
    """What the closed loop and the controller need of an output-feedback estimator."""

    def observe(self, y_outputs: Any, u_prev: Any) -> tuple[np.ndarray, np.ndarray]:
        """One sample: measured outputs ``y_outputs`` (all model outputs, model order)
        taken after ``u_prev`` was applied; returns the estimate ``(x, z)``."""
        ...

    def get_state(self) -> dict[str, Any]:
        """A snapshot of everything :meth:`observe` depends on (for resume)."""
        ...

    def set_state(self, state: dict[str, Any]) -> None:
        """Restore a :meth:`get_state` snapshot."""
        ...

    @property
    def covariance(self) -> np.ndarray:
        """Covariance of the differential-state estimate returned by :meth:`observe`
        (``nx x nx``, model units squared)."""
        ...

    def diagnostics(self) -> dict[str, float | str]:
        """Diagnostics of the last sample: ``"innovation <name>"`` per measured output,
        ``"NIS"``, and estimator-specific extras (NaN before the first sample)."""
        ...


def nis(innovation: Any, S: Any) -> float:
    """Normalized innovation squared ``nu' S^-1 nu`` (dimensionless)."""
    nu = np.ravel(np.asarray(innovation, dtype=float))
    S = np.atleast_2d(np.asarray(S, dtype=float))
    if S.shape != (nu.size, nu.size):
        raise ValueError(f"S must be {nu.size}x{nu.size} for {nu.size} innovations, "
                         f"got {S.shape}")
    return float(nu @ np.linalg.solve(S, nu))


@dataclass(frozen=True)
class NISCheck:
    """Result of :func:`nis_consistency` over a window of ``n_samples`` samples.

    Attributes:
        mean: the window's mean NIS.
        lower, upper: two-sided chi-square bounds of the mean NIS of a consistent filter
            at ``confidence``.
        n_samples: samples in the window; n_y: measured outputs per sample.
        confidence: the bounds' probability content (e.g. 0.95).
    """

    mean: float
    lower: float
    upper: float
    n_samples: int
    n_y: int
    confidence: float

    @property
    def consistent(self) -> bool:
        """Whether the mean NIS lies within the bounds."""
        return self.lower <= self.mean <= self.upper

    @property
    def overconfident(self) -> bool:
        """Mean NIS above the upper bound: the filter's covariance is too small (or the
        model is biased)."""
        return self.mean > self.upper


def nis_consistency(nis_values: Any, n_y: int, confidence: float = 0.95,
                    window: int | None = None) -> NISCheck:
    """Chi-square consistency check of a sequence of NIS values.

    Args:
        nis_values: NIS per sample (e.g. ``diagnostics()["NIS"]`` collected each sample).
        n_y: number of measured outputs (the degrees of freedom per sample), >= 1.
        confidence: probability content of the two-sided bounds, in (0, 1).
        window: use only the last ``window`` samples (default: all), >= 1.

    The sum of ``N`` independent chi-square(``n_y``) values is chi-square(``N n_y``); the
    bounds of the mean are that distribution's ``(1 -/+ confidence) / 2`` quantiles / N.
    NaN entries (samples without an update) are dropped first.
    """
    from scipy.stats import chi2

    n_y = int(n_y)
    if n_y < 1:
        raise ValueError(f"n_y must be >= 1, got {n_y}")
    if not 0 < confidence < 1:
        raise ValueError(f"confidence must be in (0, 1), got {confidence}")
    v = np.ravel(np.asarray(nis_values, dtype=float))
    if window is not None:
        if int(window) < 1:
            raise ValueError(f"window must be >= 1 sample, got {window}")
        v = v[-int(window):]
    v = v[np.isfinite(v)]
    if v.size == 0:
        raise ValueError("nis_values holds no finite NIS value (in the window)")
    if np.any(v < 0):
        raise ValueError("NIS values must be >= 0")
    n = v.size
    alpha = 1.0 - confidence
    lo = float(chi2.ppf(alpha / 2, n * n_y)) / n
    hi = float(chi2.ppf(1 - alpha / 2, n * n_y)) / n
    return NISCheck(mean=float(v.mean()), lower=lo, upper=hi, n_samples=n, n_y=n_y,
                    confidence=float(confidence))
