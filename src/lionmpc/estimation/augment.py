"""Bias removal: estimators on augmented models that return the physical state only.

A model-plant mismatch (Table AIV's controller model against the Table AIII plant: the
positive particle diffusivity ``Ds_p`` and rate constant ``k_p`` 20 % off) biases a
plain EKF: it converges from a 20-point SOC error to 2.4 points and stays there. Two
augmentations remove the bias; both give an :class:`AugmentedModel` (a
:class:`~lionmpc.models.dae.DAEModel` with extra differential states of zero dynamics,
random walks in the estimator, plus metadata), and :class:`AugmentedEstimator` runs any
:class:`~lionmpc.estimation.base.Estimator` on it and hands the controller only the
physical ``(x, z)``:

(a) **joint state and parameter estimation** (:func:`parameter_augmentation`, P2D): the
    mismatched parameters as log factors ``phi`` (``Ds_p exp(phi_1)``, ...; relative
    random walks), via :func:`lionmpc.models.p2d.symbolic.p2d_parameter_factor_model`;
(b) **output disturbance** (:func:`output_disturbance`, any DAEModel): a bias ``d`` per
    measured output, ``y = h(x, z, u) + d``.

Measured choice of the default, :data:`DEFAULT_BIAS` = ``"parameters"`` [decision].
Set-up: :class:`~lionmpc.studies.p2d.P2DStudy` cells (plant "paper" = Table AIII with
``n_r = 10``, model "paper-controller" = Table AIV with ``n_r = 4``), dt = 30 s, 2 mV
voltage noise, a closed-loop-like charge (63 A/m^2 until 4.15 V, then tapered, V <= 4.18
V, 20 min), :func:`p2d_voltage_estimator` with its defaults and the initial SOC estimate
30 points off. SOC error [points] at 10 min / at the end (20 min):

=============================  ==============  ==============  ==============  ==============
plant SOC0, guess              40 %, 10 %      40 %, 70 %      35 %, 5 %       35 %, 65 %
=============================  ==============  ==============  ==============  ==============
plain EKF                      2.09 / 0.70     2.14 / 0.72     2.21 / 0.82     2.34 / 0.84
(a) parameters Ds_p, k_p       -0.95 / -0.11   0.04 / -0.01    -1.25 / -0.09   -0.43 / -0.02
(b) voltage disturbance        -0.53 / -1.50   2.91 / 2.57     -1.27 / -2.38   3.73 / 3.08
=============================  ==============  ==============  ==============  ==============

(a) meets the aim (within 2 points after 10 min, within 1 at the end) in all four; the
plain EKF keeps its ~2-point bias through the constant-current phase; (b) does not help:
with the voltage alone a constant voltage offset and an SOC offset are nearly the same
signal (they differ only through the OCV's curvature), so the bias state trades one for
the other and ends 1.5-3 points off. (a) estimates the positive particle diffusivity to
1.95-1.99e-14 m2/s (true 2e-14, model 2.4e-14); ``k_p`` is barely identifiable from these
charges (7.47e-10, 6.31e-10, 8.85e-10, 7.97e-10 against the true 6.31e-10): estimating
``Ds_p`` alone gives the same SOC errors (-0.94 / -0.11 and 0.04 / -0.01 at 40 %), both are
kept since Table AIV changes both. Cost: one EKF step on the 35-state augmented model
takes about as long as on the 33-state model (0.6-0.8 s on the loaded machine, either).
Two settings of :func:`p2d_voltage_estimator` matter for all three variants: the SOC
prior along the lithiation direction (``soc_std``) and the lithium-inventory
pseudo-measurement (``inventory_std``); without the latter a 30-point error leaves a
lithium-inventory error and the plain EKF is 5.5 (low guess) points off at 10 min, (a)
7.2.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import casadi as ca
import numpy as np

from lionmpc.estimation.base import Estimator, innovation_key, nis
from lionmpc.estimation.observability import ObservabilityMonitor
from lionmpc.models.dae import DAEModel

#: Kinds of augmentation.
BIAS_KINDS: tuple[str, ...] = ("parameters", "disturbance")


@dataclass(frozen=True, eq=False)
class AugmentedModel:
    """A model with extra differential states (zero dynamics) appended to ``x``.

    Attributes:
        dae: the augmented model, ``x = [x_physical; extra]``.
        base_nx: number of physical differential states.
        kind: ``"parameters"`` (log parameter factors) or ``"disturbance"`` (output
            biases).
        labels: name with units of each extra state's physical value, e.g. "Positive
            particle diffusivity [m2.s-1]" or "Cell voltage bias [V]".
        to_physical: extra states -> their physical values (same units as ``labels``).
        nominal_extra: the extra states of the unaugmented model (factors 1, no bias).
    """

    dae: DAEModel
    base_nx: int
    kind: str
    labels: tuple[str, ...]
    to_physical: Callable[[np.ndarray], np.ndarray] = field(repr=False)
    nominal_extra: np.ndarray = field(repr=False)

    @property
    def n_extra(self) -> int:
        """Number of extra states."""
        return self.dae.nx - self.base_nx

    def augment(self, x: Any, extra: Any = None) -> np.ndarray:
        """``[x; extra]`` (default ``extra``: :attr:`nominal_extra`)."""
        x = np.ravel(np.asarray(x, dtype=float))
        if x.size != self.base_nx:
            raise ValueError(f"x must have {self.base_nx} entries, got {x.size}")
        e = self.nominal_extra if extra is None else np.ravel(np.asarray(extra, dtype=float))
        if e.size != self.n_extra:
            raise ValueError(f"extra must have {self.n_extra} entries, got {e.size}")
        return np.concatenate([x, e])


def parameter_augmentation(cell: Any, names: Sequence[str] = ("Ds_p", "k_p")) -> AugmentedModel:
    """Joint state and parameter estimation on a P2D cell: the parameters ``names``
    (:data:`lionmpc.models.p2d.symbolic.EXPOSABLE`) as log factors (0 = the cell's
    values)."""
    from lionmpc.models.p2d.symbolic import p2d_parameter_factor_model

    fm = p2d_parameter_factor_model(cell, names)
    return AugmentedModel(dae=fm.dae, base_nx=fm.nx_cell, kind="parameters",
                          labels=fm.labels, to_physical=fm.values,
                          nominal_extra=np.zeros(len(fm.names)))


def _bias_label(label: str) -> str:
    """``"Cell voltage [V]"`` -> ``"Cell voltage bias [V]"``."""
    if label.endswith("]") and " [" in label:
        i = label.rindex(" [")
        return f"{label[:i]} bias{label[i:]}"
    return f"{label} bias"


def output_disturbance(model: DAEModel, outputs: Sequence[str] = ("V",)) -> AugmentedModel:
    """Output-disturbance model of any DAEModel: a bias state ``d_i`` (zero dynamics)
    per output in ``outputs`` (distinct, at least one), added to that output."""
    if not isinstance(model, DAEModel):
        raise TypeError(f"model must be a DAEModel, got {type(model).__name__}")
    outputs = tuple(outputs)
    if not outputs or len(set(outputs)) != len(outputs):
        raise ValueError(f"outputs must name distinct outputs (at least one), got {outputs!r}")
    for o in outputs:
        model.output_index(o)  # KeyError naming the known outputs
    nx, nd = model.nx, len(outputs)
    sym = ca.SX if isinstance(model.x, ca.SX) else ca.MX
    x_aug = sym.sym("x", nx + nd)
    old = list(model.outputs.values())
    ode, alg, *outs = ca.substitute([model.ode, model.alg, *old], [model.x], [x_aug[:nx]])
    new_out = dict(zip(model.outputs, outs, strict=True))
    for i, o in enumerate(outputs):
        new_out[o] = new_out[o] + x_aug[nx + i]
    x_names = list(model.x_names) or [f"x[{i}]" for i in range(nx)]
    dae = DAEModel(
        x=x_aug, z=model.z, u=model.u, ode=ca.vertcat(ode, sym.zeros(nd, 1)), alg=alg,
        outputs=new_out, output_labels=dict(model.output_labels),
        x_names=[*x_names, *(f"bias_{o}" for o in outputs)], z_names=list(model.z_names),
        u_names=list(model.u_names), name=f"{model.name}_bias", parameters=model.parameters)
    return AugmentedModel(dae=dae, base_nx=nx, kind="disturbance",
                          labels=tuple(_bias_label(model.label(o)) for o in outputs),
                          to_physical=lambda e: np.ravel(np.asarray(e, dtype=float)).copy(),
                          nominal_extra=np.zeros(nd))


class AugmentedEstimator:
    """Any estimator on an :class:`AugmentedModel`, seen from outside as an estimator of
    the physical model (it follows :class:`~lionmpc.estimation.base.Estimator`).

    Args:
        inner: the estimator running on ``augmented.dae`` (e.g. an
            :class:`~lionmpc.estimation.ekf.ExtendedKalmanFilter` or an MHE).
        augmented: the augmented model.
        observability: optional monitor on ``augmented.dae``; fed with each estimate
            (and the inner estimator's ``A`` when it has ``linearization()``).
        pseudo_measurements: outputs whose measured value is replaced by a known
            constant before the inner estimator sees it (output name -> value), e.g.
            the conserved solid lithium inventory of the model ``"n_Li_solid"``: a
            constraint the equations keep exactly, fed to the estimator as a
            measurement (the inner estimator must list it among its measured outputs).

    :meth:`observe` returns the physical ``(x, z)``; :attr:`covariance` is the physical
    block of the inner covariance; :attr:`parameters` the extra states' physical
    values by label, also part of :meth:`diagnostics` (with their standard deviations).
    """

    def __init__(self, inner: Any, augmented: AugmentedModel,
                 observability: ObservabilityMonitor | None = None,
                 pseudo_measurements: dict[str, float] | None = None) -> None:
        if not isinstance(augmented, AugmentedModel):
            raise TypeError(f"augmented must be an AugmentedModel, got "
                            f"{type(augmented).__name__}")
        if not isinstance(inner, Estimator):
            raise TypeError(f"inner must follow the Estimator protocol (observe, get_state, "
                            f"set_state, covariance, diagnostics), got {type(inner).__name__}")
        model = getattr(inner, "model", None)
        if model is not None and model is not augmented.dae:
            raise ValueError("inner must run on augmented.dae (its model is "
                             f"{getattr(model, 'name', model)!r}, not {augmented.dae.name!r})")
        cov = np.asarray(inner.covariance)
        if cov.shape != (augmented.dae.nx, augmented.dae.nx):
            raise ValueError(f"inner.covariance must be {augmented.dae.nx}x"
                             f"{augmented.dae.nx} (the augmented state), got {cov.shape}")
        self.inner, self.augmented, self.observability = inner, augmented, observability
        self.pseudo_measurements = dict(pseudo_measurements or {})
        self._pseudo = [(augmented.dae.output_index(k), float(v))
                        for k, v in self.pseudo_measurements.items()]
        self._x_aug: np.ndarray | None = None

    @property
    def x_augmented(self) -> np.ndarray | None:
        """The last augmented estimate (``None`` before the first sample)."""
        return None if self._x_aug is None else self._x_aug.copy()

    def observe(self, y_outputs: Any, u_prev: Any) -> tuple[np.ndarray, np.ndarray]:
        """One sample of the inner estimator; returns the physical ``(x, z)``."""
        if self._pseudo:
            y_outputs = np.ravel(np.asarray(y_outputs, dtype=float)).copy()
            for i, v in self._pseudo:
                y_outputs[i] = v
        x, z = self.inner.observe(y_outputs, u_prev)
        x = np.ravel(np.asarray(x, dtype=float))
        self._x_aug = x.copy()
        if self.observability is not None:
            lin = self.inner.linearization() if hasattr(self.inner, "linearization") else {}
            self.observability.push(x, z, u_prev, lin.get("A"))
        return x[: self.augmented.base_nx].copy(), np.ravel(np.asarray(z, dtype=float))

    @property
    def covariance(self) -> np.ndarray:
        """Covariance of the physical differential states (``base_nx`` square)."""
        n = self.augmented.base_nx
        return np.asarray(self.inner.covariance)[:n, :n].copy()

    @property
    def parameters(self) -> dict[str, float]:
        """Current estimates of the extra states in physical units, by label (the
        nominal values before the first sample)."""
        x = self._x_aug
        extra = (self.augmented.nominal_extra if x is None else x[self.augmented.base_nx:])
        vals = self.augmented.to_physical(extra)
        return dict(zip(self.augmented.labels, (float(v) for v in vals), strict=True))

    def diagnostics(self) -> dict[str, float | str]:
        """The inner estimator's diagnostics, the :attr:`parameters`, their standard
        deviations (``"std <label>"``: relative [-] for log parameter factors, physical
        units for biases) and the observability monitor's entries. With
        :attr:`pseudo_measurements`, ``"NIS"`` is on the real measurements only and
        ``"NIS pseudo"`` on the pseudo-measurements (their innovations stay under
        ``"innovation <name>"``)."""
        out = dict(self.inner.diagnostics())
        if self._pseudo:
            out.update(self._real_nis())
        out.update(self.parameters)
        n = self.augmented.base_nx
        sd = np.sqrt(np.clip(np.diag(np.asarray(self.inner.covariance))[n:], 0.0, None))
        for lab, s in zip(self.augmented.labels, sd, strict=True):
            key = (f"std {lab.rsplit(' [', 1)[0]} [-]" if self.augmented.kind == "parameters"
                   else f"std {lab}")
            out[key] = float(s)
        if self.observability is not None:
            out.update(self.observability.diagnostics())
        return out

    def _real_nis(self) -> dict[str, float]:
        """With pseudo-measurements: ``"NIS"`` on the real measurements only (the
        sub-block of the inner ``S``; chi-square with their number of degrees of freedom)
        and ``"NIS pseudo"`` of the pseudo-measurements apart (their innovation is ~0 by
        construction, so counting them as degrees of freedom biases the NIS low)."""
        measured = list(getattr(self.inner, "measured", ()))
        S = getattr(self.inner, "innovation_covariance", None)
        pseudo = [measured.index(k) for k in self.pseudo_measurements if k in measured]
        real = [i for i in range(len(measured)) if i not in pseudo]
        nan = float("nan")
        if S is None or not real or not np.all(np.isfinite(S)):
            return {"NIS": nan, "NIS pseudo": nan}
        d = self.inner.diagnostics()
        nu = np.array([float(d[innovation_key(measured[i])]) for i in range(len(measured))])
        return {"NIS": nis(nu[real], S[np.ix_(real, real)]),
                "NIS pseudo": nis(nu[pseudo], S[np.ix_(pseudo, pseudo)]) if pseudo else nan}

    def get_state(self) -> dict[str, Any]:
        """The inner estimator's snapshot, the last augmented estimate and the monitor."""
        st: dict[str, Any] = {"inner": self.inner.get_state(),
                              "x_aug": (np.zeros(0) if self._x_aug is None
                                        else self._x_aug.copy())}
        if self.observability is not None:
            st["observability"] = self.observability.get_state()
        return st

    def set_state(self, state: dict[str, Any]) -> None:
        """Restore a :meth:`get_state` snapshot."""
        xa = np.ravel(np.asarray(state["x_aug"], dtype=float))
        if xa.size not in (0, self.augmented.dae.nx):
            raise ValueError(f"x_aug must have 0 or {self.augmented.dae.nx} entries, "
                             f"got {xa.size}")
        self.inner.set_state(state["inner"])
        self._x_aug = None if xa.size == 0 else xa.copy()
        if self.observability is not None and "observability" in state:
            self.observability.set_state(state["observability"])


#: Default bias removal of :func:`p2d_voltage_estimator` (chosen by measurement, see there).
DEFAULT_BIAS = "parameters"


def p2d_voltage_estimator(
    model_cell: Any, dt: float, soc_guess: float, R_v: float, bias: str | None = DEFAULT_BIAS,
    Q_w: float = 1e-6, P0: float = 1e-2, soc_std: float = 30.0,
    parameters: Sequence[str] = ("Ds_p", "k_p"),
    parameter_std: float = 0.3, parameter_walk: float = 1e-3, bias_std: float = 0.05,
    bias_walk: float = 1e-4, inventory_std: float | None = 1e-4,
    observability: bool = True, options: Any = None, estimator: str = "ekf",
    iterations: int | None = None, mhe_N: int = 10, q_soc: float = 0.0,
) -> Any:
    """An EKF (or MHE) measuring the cell voltage of a P2D model cell, with bias removal.

    Args:
        model_cell: the controller's :class:`~lionmpc.models.p2d.P2DCell`.
        dt: sampling time [s]; soc_guess: initial SOC estimate of a rested cell [%].
        R_v: voltage noise variance [V^2].
        bias: ``"parameters"`` (joint estimation of ``parameters`` as log factors),
            ``"disturbance"`` (a voltage bias state) or ``None`` (the plain EKF of
            :func:`lionmpc.studies.p2d.runs.voltage_ekf`, wrapped).
        Q_w, P0: process-noise and initial covariance of the physical states (model
            units, per interval), independent per state.
        soc_std: prior standard deviation of the SOC guess [%], added to ``P0`` along
            the uniform-lithiation direction ``v`` (``P0 I + soc_std^2 v v'``, ``v`` from
            :func:`~lionmpc.estimation.observability.p2d_soc_direction`): independent
            per-node variances alone put little variance on the electrode *average*
            (the SOC), and the filter would take a 30-point error for an outlier.
        parameters: P2D parameter fields to estimate (``bias="parameters"``).
        parameter_std: prior standard deviation of the log factors [-] (0.3: 30 %).
        parameter_walk: random-walk standard deviation of the log factors per interval.
        bias_std: prior standard deviation of the voltage bias [V].
        bias_walk: its random-walk standard deviation per interval [V].
        inventory_std: relative standard deviation [-] of the lithium-inventory
            pseudo-measurement (``"n_Li_solid"`` = the model's inventory, conserved by
            the equations); ``None``: voltage only. Without it a 30-point initial error
            leaves a lithium-inventory error (a lower negative and a right positive
            stoichiometry fit the voltage) that decays over tens of minutes.
        observability: attach an :class:`ObservabilityMonitor` of the SOC (window 10,
            threshold 1 SOC point, ``R_v`` noise).
        options: integrator options (default: the P2D simulation defaults).
        estimator: ``"ekf"`` (:class:`~lionmpc.estimation.ekf.ExtendedKalmanFilter`) or
            ``"mhe"`` (:class:`~lionmpc.estimation.mhe.MovingHorizonEstimator`, window
            ``mhe_N`` samples), same model, covariances and bounds.
        iterations: the EKF's update iterations (``None``: the EKF's default).
        q_soc: process noise along the SOC direction [SOC points^2 per interval], added
            to ``Q_w`` as ``q_soc v v'``.

    Returns:
        an :class:`AugmentedEstimator` (the plain EKF too, with no extra states when
        ``bias`` is ``None``, so that all three expose the same diagnostics).
    """
    from lionmpc.estimation.ekf import ExtendedKalmanFilter
    from lionmpc.estimation.observability import p2d_soc_direction
    from lionmpc.models.p2d.simulate import DEFAULT_OPTIONS

    if estimator not in ("ekf", "mhe"):
        raise ValueError(f"estimator must be 'ekf' or 'mhe', got {estimator!r}")
    if bias is not None and bias not in BIAS_KINDS:
        raise ValueError(f"bias must be None or one of {', '.join(BIAS_KINDS)}, got {bias!r}")
    for name, v in (("parameter_std", parameter_std), ("bias_std", bias_std),
                    ("soc_std", soc_std)):
        if not v > 0:
            raise ValueError(f"{name} must be > 0, got {v}")
    for name, v in (("parameter_walk", parameter_walk), ("bias_walk", bias_walk)):
        if not v >= 0:
            raise ValueError(f"{name} must be >= 0, got {v}")
    base = model_cell.dae
    if bias == "parameters":
        aug = parameter_augmentation(model_cell, parameters)
        lo_e, hi_e, p0_e, q_e = np.log(0.1), np.log(10.0), parameter_std**2, parameter_walk**2
    elif bias == "disturbance":
        aug = output_disturbance(base, ("V",))
        lo_e, hi_e, p0_e, q_e = -0.5, 0.5, bias_std**2, bias_walk**2
    else:  # no extra states: the plain EKF behind the same interface
        aug = AugmentedModel(dae=base, base_nx=base.nx, kind="none", labels=(),
                             to_physical=lambda e: np.zeros(0), nominal_extra=np.zeros(0))
        lo_e = hi_e = p0_e = q_e = 0.0
    nx, ne = base.nx, aug.n_extra
    xs = model_cell.layout.x_slices()
    lb, ub = np.full(nx, 1e-4), np.full(nx, 1 - 1e-4)  # stoichiometries
    for key in ("c_p", "c_s", "c_n"):  # electrolyte c / c0
        lb[xs[key]], ub[xs[key]] = 1e-3, 10.0
    xg, zg = model_cell.initial_state(soc_guess)
    v = np.r_[p2d_soc_direction(model_cell), np.zeros(ne)]
    P_init = np.diag(np.r_[np.full(nx, P0), np.full(ne, p0_e)]) + soc_std**2 * np.outer(v, v)
    measured, R = ["V"], [float(R_v)]
    pseudo: dict[str, float] = {}
    if inventory_std is not None:
        if not inventory_std > 0:
            raise ValueError(f"inventory_std must be None or > 0, got {inventory_std}")
        n_li = base.evaluate_outputs(xg, zg, [0.0])["n_Li_solid"]
        measured.append("n_Li_solid")
        R.append((inventory_std * n_li) ** 2)
        pseudo["n_Li_solid"] = n_li
    Q = np.diag(np.r_[np.full(nx, Q_w), np.full(ne, q_e)]) + q_soc * np.outer(v, v)
    common: dict[str, Any] = {
        "Q_w": Q, "R_v": np.diag(R), "x0": aug.augment(xg), "z0": zg, "P0": P_init,
        "options": options or DEFAULT_OPTIONS, "x_lb": np.r_[lb, np.full(ne, lo_e)],
        "x_ub": np.r_[ub, np.full(ne, hi_e)]}
    if estimator == "mhe":
        from lionmpc.estimation.mhe import MovingHorizonEstimator

        ekf: Any = MovingHorizonEstimator(aug.dae, dt, measured, N=int(mhe_N), **common)
    else:
        if iterations is not None:
            common["iterations"] = int(iterations)
        ekf = ExtendedKalmanFilter(aug.dae, dt, measured, **common)
    mon = (ObservabilityMonitor(aug.dae, ["V"], R_v, v)
           if observability else None)
    return AugmentedEstimator(ekf, aug, mon, pseudo_measurements=pseudo)
