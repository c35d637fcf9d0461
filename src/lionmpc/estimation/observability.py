"""Observability warning: can the measured outputs tell a state offset apart?

Criterion [decision]. Along a direction ``v`` of the state that matters (for the P2D
the uniform lithiation that changes the SOC by one point with the lithium inventory
kept, :func:`p2d_soc_direction`; for the thin film ``dy``), an offset ``delta v`` at the
start of a window of the last ``N`` samples changes the measured outputs, to first
order, by ``C_k Phi_k v delta`` (``Phi_k = A_k ... A_1`` from the estimator's
linearization, ``C_k = h_x - h_z g_z^-1 g_x``). Its noise-normalized energy is the
observability Gramian of the window along ``v``::

    J = sum_k (C_k Phi_k v)' R_v^-1 (C_k Phi_k v),      resolution = 1 / sqrt(J)

``resolution`` is the offset (units of the quantity, e.g. SOC points) that the window's
measurements see at one noise standard deviation, *with every other state known*. It
is an optimistic bound: when even it exceeds ``threshold``, the outputs alone cannot
pin the quantity down to ``threshold`` (the flat OCV plateaus of graphite, a
high-noise sensor), and the monitor raises the flag ``"weakly observable"`` and records
a message (no ``warnings.warn``: the closed loop keeps running, the record says why the
estimate may drift). Default: ``N = 10`` samples, ``threshold = 1`` unit (one SOC
point, the accuracy the bias-free estimators aim at). At rest ``C v`` is the OCV slope
``dU/dSOC``, so for the paper's cell (slope >= 2.7 mV per SOC point between 0 and 100 %)
with a 2 mV sensor ``resolution <= 0.23`` points: never flagged; with a 10 mV sensor
(flag below 10 / sqrt(10) = 3.2 mV per point) the plateau at about 30-45 % SOC
(2.7-3.1 mV/%) is flagged and 60-100 % (> 8 mV/%) is not (tested at 35 % and 90 %).
"""

from __future__ import annotations

from collections import deque
from typing import Any

import casadi as ca
import numpy as np

from lionmpc.models.dae import DAEModel

FLAG_KEY = "weakly observable"
MESSAGE_KEY = "observability message"


def p2d_soc_direction(cell: Any, soc: float = 50.0) -> np.ndarray:
    """State change of a rested P2D cell per SOC point [1/%]: ``d initial_state / d SOC``
    (uniform stoichiometries, inventory preserved; linear in SOC, so constant)."""
    h = 1.0
    xp, _ = cell.initial_state(soc + h)
    xm, _ = cell.initial_state(soc - h)
    return (xp - xm) / (2.0 * h)


class ObservabilityMonitor:
    """Windowed observability of one state direction from measured outputs.

    Args:
        model: the estimator's model (its ``C`` is computed here at each estimate).
        measured: names of the measured outputs.
        R_v: their noise covariance (output units squared; scalar, vector or matrix).
        direction: state change per unit of the quantity (``model.nx`` entries, or
            fewer: padded with zeros, for augmented models whose extra states come last).
        quantity: name with units of the quantity, e.g. ``"SOC [%]"``.
        window: samples in the window, >= 1.
        threshold: flag when the resolution exceeds this [quantity units], > 0.
    """

    def __init__(self, model: DAEModel, measured: Any, R_v: Any, direction: Any,
                 quantity: str = "SOC [%]", window: int = 10, threshold: float = 1.0) -> None:
        self.measured = tuple(measured)
        idx = [model.output_index(n) for n in self.measured]
        ny = len(idx)
        R = np.asarray(R_v, dtype=float)
        R = R * np.eye(ny) if R.ndim == 0 else (np.diag(R) if R.ndim == 1 else R)
        if R.shape != (ny, ny) or np.min(np.linalg.eigvalsh(R)) <= 0:
            raise ValueError(f"R_v must be a positive definite {ny}x{ny} covariance")
        v = np.ravel(np.asarray(direction, dtype=float))
        if v.size > model.nx or not np.any(v):
            raise ValueError(f"direction must be a nonzero vector of at most nx = "
                             f"{model.nx} entries, got {v.size}")
        if int(window) < 1:
            raise ValueError(f"window must be >= 1 sample, got {window}")
        if not threshold > 0:
            raise ValueError(f"threshold must be > 0, got {threshold}")
        self.direction = np.concatenate([v, np.zeros(model.nx - v.size)])
        self.R_inv = np.linalg.inv(R)
        self.quantity, self.window, self.threshold = quantity, int(window), float(threshold)
        y = ca.vertcat(*[model.outputs[n] for n in self.measured])
        self._jac = ca.Function("obs_jac", [model.x, model.z, model.u],
                                [ca.jacobian(y, model.x), ca.jacobian(y, model.z),
                                 ca.jacobian(model.alg, model.x),
                                 ca.jacobian(model.alg, model.z)])
        self._nz = model.nz
        self._hist: deque[tuple[np.ndarray | None, np.ndarray]] = deque(maxlen=self.window)
        self.samples = 0
        self.resolution = float("nan")
        self.flag = False
        #: recorded messages, one per onset of the flag
        self.messages: list[str] = []

    def output_jacobian(self, x: Any, z: Any, u: Any) -> np.ndarray:
        """``C = h_x - h_z g_z^-1 g_x`` at ``(x, z, u)`` (algebraic states eliminated)."""
        hx, hz, gx, gz = (np.asarray(m) for m in self._jac(x, z, u))
        return hx - hz @ np.linalg.solve(gz, gx) if self._nz else hx

    def push(self, x: Any, z: Any, u: Any, A: Any = None) -> float:
        """Add a sample (estimate ``x, z`` under input ``u``; ``A`` the transition into
        it, ``None`` = identity) and return the window's resolution."""
        C = self.output_jacobian(x, z, u)
        self._hist.append((None if A is None else np.asarray(A, dtype=float), C))
        self.samples += 1
        J, d = 0.0, self.direction.copy()
        for i, (Ak, Ck) in enumerate(self._hist):
            if i > 0 and Ak is not None:
                d = Ak @ d
            e = Ck @ d
            J += float(e @ self.R_inv @ e)
        self.resolution = 1.0 / np.sqrt(J) if J > 0 else float("inf")
        was = self.flag
        self.flag = bool(self.resolution > self.threshold)
        if self.flag and not was:
            self.messages.append(
                f"sample {self.samples - 1}: weakly observable: an offset of "
                f"{self.resolution:.3g} in {self.quantity} changes "
                f"{', '.join(self.measured)} by one noise std over the last "
                f"{len(self._hist)} samples (threshold {self.threshold:g})")
        return self.resolution

    def diagnostics(self) -> dict[str, float | str]:
        """``"weakly observable"`` (1.0 or 0.0), ``"resolution <quantity>"`` and
        ``"observability message"`` (the last message while flagged, else "")."""
        return {FLAG_KEY: 1.0 if self.flag else 0.0,
                f"resolution {self.quantity}": float(self.resolution),
                MESSAGE_KEY: self.messages[-1] if self.flag and self.messages else ""}

    def get_state(self) -> dict[str, Any]:
        """Window, counters and messages (copies) for resume."""
        return {"A": [np.full((0, 0), np.nan) if a is None else a.copy()
                      for a, _ in self._hist],
                "C": [c.copy() for _, c in self._hist], "samples": int(self.samples),
                "resolution": float(self.resolution), "flag": bool(self.flag),
                "messages": list(self.messages)}

    def set_state(self, state: dict[str, Any]) -> None:
        """Restore a :meth:`get_state` snapshot."""
        self._hist.clear()
        for a, c in zip(state["A"], state["C"], strict=True):
            a = np.asarray(a, dtype=float)
            self._hist.append((None if a.size == 0 else a, np.atleast_2d(
                np.asarray(c, dtype=float))))
        self.samples = int(state["samples"])
        self.resolution = float(state["resolution"])
        self.flag = bool(state["flag"])
        self.messages = [str(m) for m in state["messages"]]
