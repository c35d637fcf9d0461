"""Extended Kalman filter on a sampled DAE: output feedback instead of full state feedback.

The paper assumes the full plant state is measured and names state estimation as
future work. This filter estimates the differential states of a
:class:`~lionmpc.models.dae.DAEModel` from measured outputs (e.g. the cell voltage)::

    x_{k+1} = F(x_k, u_k) + w_k,        w_k ~ N(0, Q_w)     (one interval dt, IDAS)
    y_k     = h(x_k, z(x_k, u_{k-1}), u_{k-1}) + v_k,   v_k ~ N(0, R_v)

``A = dF/dx`` comes from the integrator's forward sensitivities (CasADi), and the
output Jacobian eliminates the algebraic states exactly:
``C = h_x - h_z g_z^{-1} g_x``. Use it as the ``estimator`` of
:func:`~lionmpc.control.loop.run_closed_loop`, which calls :meth:`observe` with the
measured outputs every sample.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import casadi as ca
import numpy as np

from lionmpc.estimation.base import NIS_KEY, innovation_key, nis
from lionmpc.models.dae import ConsistencyError, DAEModel
from lionmpc.models.simulator import IntegratorOptions, make_integrator


def _cov(name: str, value: Any, n: int) -> np.ndarray:
    a = np.asarray(value, dtype=float)
    if a.ndim == 0:
        a = float(a) * np.eye(n)
    elif a.ndim == 1:
        a = np.diag(a)
    if a.shape != (n, n) or not np.allclose(a, a.T) or np.min(np.linalg.eigvalsh(a)) < 0:
        raise ValueError(f"{name} must be a scalar, a vector of {n} or a symmetric positive "
                         f"semi-definite {n}x{n} matrix")
    return a


class ExtendedKalmanFilter:
    """EKF for a DAE model sampled every ``dt`` seconds.

    Args:
        model: the estimator's model (usually the controller's model).
        dt: sampling time [s].
        measured: names of the measured outputs (e.g. ``("V",)``).
        Q_w: process-noise covariance of the differential states (scalar, diagonal
            vector or matrix), in the model's own state units per interval.
        R_v: measurement-noise covariance (units of the measured outputs squared).
        x0: initial estimate; z0: guess of the algebraic states; P0: its covariance.
        options: integrator options of the prediction.
        x_lb, x_ub: bounds of the model's domain; corrected estimates are projected on
            them (a linearized update can jump out of, e.g., 0 < mole fraction < 1).
        iterations: Gauss-Newton iterations of the update (default ``3``: the iterated
            EKF, which re-linearizes the output at each iterate, ``x_{i+1} = x^- + K_i (y
            - h(x_i) - C_i (x^- - x_i))``, and stops early once the step is below
            ``1e-10`` in every state; the covariance update uses the last iterate's
            ``C``). ``1`` is the textbook EKF (one linearization at the prediction),
            opt-in and less accurate: on issue 11's P2D output-feedback study (EKF with
            parameter estimation) its SOC error from 10 min on was 2.53 SOC points
            against 0.63 with 3 iterations.
    """

    def __init__(
        self, model: DAEModel, dt: float, measured: Sequence[str], Q_w: Any, R_v: Any,
        x0: Any, z0: Any, P0: Any, options: IntegratorOptions | None = None,
        x_lb: Any = -np.inf, x_ub: Any = np.inf, iterations: int = 3,
    ) -> None:
        if not dt > 0:
            raise ValueError(f"dt must be > 0 s, got {dt}")
        if int(iterations) != iterations or iterations < 1:
            raise ValueError(f"iterations must be an integer >= 1, got {iterations!r}")
        self.iterations = int(iterations)
        self.model, self.dt = model, float(dt)
        self.measured = tuple(measured)
        if not self.measured:
            raise ValueError("measured must name at least one output")
        self._idx = [model.output_index(n) for n in self.measured]
        nx, nz, nu = model.nx, model.nz, model.nu
        self.Q_w = _cov("Q_w", Q_w, nx)
        self.R_v = _cov("R_v", R_v, len(self.measured))
        F = make_integrator(model, self.dt, options or IntegratorOptions(), name="ekf_pred")
        X, Z, U = ca.MX.sym("x", nx), ca.MX.sym("z", nz), ca.MX.sym("u", nu)
        res = F(x0=X, z0=Z, p=U)
        self._predict_fn = ca.Function("ekf_predict", [X, Z, U],
                                       [res["xf"], res["zf"], ca.jacobian(res["xf"], X)])
        y = ca.vertcat(*[model.outputs[n] for n in self.measured])
        self._meas_fn = ca.Function(
            "ekf_meas", [model.x, model.z, model.u],
            [y, ca.jacobian(y, model.x), ca.jacobian(y, model.z),
             ca.jacobian(model.alg, model.x), ca.jacobian(model.alg, model.z)])
        self.x = np.ravel(np.asarray(x0, dtype=float)).copy()
        self.z = np.ravel(np.asarray(z0, dtype=float)).copy()
        self.P = _cov("P0", P0, nx)
        self.x_lb = np.broadcast_to(np.asarray(x_lb, dtype=float), (nx,)).copy()
        self.x_ub = np.broadcast_to(np.asarray(x_ub, dtype=float), (nx,)).copy()
        if np.any(self.x_lb >= self.x_ub):
            raise ValueError("x_lb must be below x_ub")
        self._started = False
        self.innovations: list[np.ndarray] = []
        #: updates rejected because the corrected state had no consistent algebraic state
        self.skipped_updates = 0
        self._last: dict[str, np.ndarray] = {}  # innovation, S, C, A of the last sample

    def predict(self, u: Any) -> None:
        """Propagate the estimate and covariance over one interval with input ``u``."""
        u = np.ravel(np.asarray(u, dtype=float))
        self.z = self.model.consistent_algebraic(self.x, u, self.z)  # the input jumped
        xf, zf, A = self._predict_fn(self.x, self.z, u)
        A = np.asarray(A)
        self._last["A"] = A
        self.x, self.z = np.asarray(xf).ravel(), np.asarray(zf).ravel()
        self.P = A @ self.P @ A.T + self.Q_w

    def _linearize(self, x: np.ndarray, z: np.ndarray, u: np.ndarray
                   ) -> tuple[np.ndarray, np.ndarray]:
        """``(h(x), C)`` of the measured outputs at ``(x, z)``, the algebraic states
        eliminated exactly."""
        y_hat, hx, hz, gx, gz = (np.asarray(v) for v in self._meas_fn(x, z, u))
        C = hx - hz @ np.linalg.solve(gz, gx) if self.model.nz else hx
        return y_hat.ravel(), C

    def update(self, y: Any, u: Any) -> None:
        """Correct with measurements ``y`` (of :attr:`measured`) taken under input ``u``
        (:attr:`iterations` Gauss-Newton iterations; one is the textbook EKF)."""
        u = np.ravel(np.asarray(u, dtype=float))
        y = np.ravel(np.asarray(y, dtype=float))
        self.z = self.model.consistent_algebraic(self.x, u, self.z)
        x_prior, xi, zi = self.x, self.x, self.z
        y_hat, C = self._linearize(xi, zi, u)
        innov = y - y_hat  # the prior's innovation (reported, NIS)
        S0 = C @ self.P @ C.T + self.R_v
        self.innovations.append(innov)
        self._last.update(innovation=innov, S=S0, C=C)
        for i in range(self.iterations):
            S = C @ self.P @ C.T + self.R_v
            K = np.linalg.solve(S, C @ self.P).T
            x_new = np.clip(x_prior + K @ (y - y_hat - C @ (x_prior - xi)),
                            self.x_lb, self.x_ub)
            try:
                z_new = self.model.consistent_algebraic(x_new, u, zi)
            except ConsistencyError:  # the corrected state left the model's domain
                if i == 0:
                    self.skipped_updates += 1
                    return
                break  # keep the last consistent iterate (its K, C)
            step = np.max(np.abs(x_new - xi))
            xi, zi, K_last, C_last = x_new, z_new, K, C
            if i + 1 < self.iterations and step > 1e-10:
                y_hat, C = self._linearize(xi, zi, u)
            else:
                break
        self.x, self.z = xi, zi
        I_KC = np.eye(self.model.nx) - K_last @ C_last
        self.P = I_KC @ self.P @ I_KC.T + K_last @ self.R_v @ K_last.T  # Joseph form

    def observe(self, y_outputs: Any, u_prev: Any) -> tuple[np.ndarray, np.ndarray]:
        """One sample: predict over the interval that just ended (from the second
        sample on) with the input applied over it, ``u_prev``, then update with the
        measured outputs. ``y_outputs`` holds *all* model outputs in the model's order
        (as the closed loop measures them); the filter uses its :attr:`measured`
        entries. Returns the estimate ``(x, z)``."""
        u_prev = np.ravel(np.asarray(u_prev, dtype=float))
        if self._started:  # u_prev was applied over the interval that just ended
            self.predict(u_prev)
        self.update(np.ravel(y_outputs)[self._idx], u_prev)
        self._started = True
        return self.x.copy(), self.z.copy()

    @property
    def covariance(self) -> np.ndarray:
        """Covariance ``P`` of the differential-state estimate (a copy, nx x nx)."""
        return self.P.copy()

    def diagnostics(self) -> dict[str, float | str]:
        """The last update: ``"innovation <name>"`` [output units] per measured output,
        ``"NIS"`` (``nu' S^-1 nu``), ``"innovation std <name>"`` (``sqrt(S_ii)``) and
        ``"skipped updates"``; NaN before the first sample (see
        :mod:`lionmpc.estimation.base`)."""
        nu = self._last.get("innovation")
        S = self._last.get("S")
        out: dict[str, float | str] = {}
        for i, name in enumerate(self.measured):
            out[innovation_key(name)] = float(nu[i]) if nu is not None else float("nan")
        out[NIS_KEY] = nis(nu, S) if nu is not None else float("nan")
        for i, name in enumerate(self.measured):
            out[f"innovation std {name}"] = (float(np.sqrt(S[i, i])) if S is not None
                                             else float("nan"))
        out["skipped updates"] = float(self.skipped_updates)
        return out

    @property
    def innovation_covariance(self) -> np.ndarray | None:
        """``S = C P^- C' + R_v`` of the last update (a copy, n_y x n_y, output units
        squared; None before the first sample)."""
        S = self._last.get("S")
        return None if S is None else S.copy()

    def linearization(self) -> dict[str, np.ndarray]:
        """The last sample's ``A = dF/dx`` (prediction into it; absent at the first
        sample) and ``C`` (its update), copies."""
        return {k: self._last[k].copy() for k in ("A", "C") if k in self._last}

    # ----- checkpoints (resuming a recorded closed loop) ---------------------------------
    def get_state(self) -> dict[str, Any]:
        """Everything :meth:`observe` depends on besides the model: the estimate
        ``x, z``, its covariance ``P``, whether the first sample was seen, the innovation
        history and the count of skipped updates (copies; JSON-storable with
        :func:`lionmpc.control.recording.encode`)."""
        return {"x": self.x.copy(), "z": self.z.copy(), "P": self.P.copy(),
                "started": bool(self._started),
                "innovations": np.array(self.innovations, dtype=float).reshape(
                    len(self.innovations), len(self.measured)),
                "skipped_updates": int(self.skipped_updates)}

    def set_state(self, state: dict[str, Any]) -> None:
        """Restore a :meth:`get_state` snapshot (shapes and finiteness checked first)."""
        nx, nz = self.model.nx, self.model.nz
        x = np.ravel(np.asarray(state["x"], dtype=float))
        z = np.ravel(np.asarray(state["z"], dtype=float))
        P = np.asarray(state["P"], dtype=float)
        if x.size != nx or z.size != nz or P.shape != (nx, nx):
            raise ValueError(f"EKF state must have x of {nx}, z of {nz} and P of {nx}x{nx} "
                             f"entries, got {x.size}, {z.size} and {P.shape}")
        if not (np.all(np.isfinite(x)) and np.all(np.isfinite(z)) and np.all(np.isfinite(P))):
            raise ValueError("EKF state must be finite")
        innov = np.asarray(state.get("innovations", np.zeros((0, len(self.measured)))),
                           dtype=float).reshape(-1, len(self.measured))
        self.x, self.z, self.P = x.copy(), z.copy(), P.copy()
        self._started = bool(state["started"])
        self.innovations = [row.copy() for row in innov]
        self.skipped_updates = int(state.get("skipped_updates", 0))
