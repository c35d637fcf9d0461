"""Settings of the estimation study: :class:`EstimationStudy`.

The cells are the P2D study's (:class:`~lionmpc.studies.p2d.P2DStudy`): plant Table
AIII (``"paper"``), estimator and controller model Table AIV (``"paper-controller"``,
``Ds_p`` and ``k_p`` mismatched). Decisions (docs/estimation.md):

* **Start.** The plant is a rested cell at ``soc0 = 35 %``; every estimator starts 30
  SOC points wrong in both directions, ``soc_guesses = (5, 65)`` [%].
* **Measurement.** The cell voltage only, with ``v_noise = 2 mV`` (std) of Gaussian
  noise; the filters use ``R_v = v_noise^2``.
* **Covariances** [decision, measured]: ``P0 = p0_floor I + sigma_soc^2 d d'`` with
  ``d = dx_rest/dSOC`` (:func:`~lionmpc.estimation.observability.p2d_soc_direction`),
  ``sigma_soc = 30`` points, ``p0_floor = 1e-2``; ``Q_w = q_floor I + q_soc d d'`` with
  ``q_floor = 1e-6``, ``q_soc = 0``: the set-up of the bias removal
  (:func:`lionmpc.estimation.augment.p2d_voltage_estimator`), for every estimator and
  bias removal alike, so that they differ only in what is compared. Measured on the
  open-loop run (15 min from a 5 % guess, plant at 35 %; SOC error from 10 min on / at
  the end, points): EKF 1.11 / 0.73, EKF + parameters 0.47 / 0.27, EKF + disturbance
  0.98 / 0.84. A covariance along ``d`` alone (``p0_floor = 1e-8``, ``q_soc = 1e-2``)
  gave the plain EKF 0.97 / 0.89 but froze the joint parameter estimation (21 / 17
  points: the log factors took the whole innovation); a diagonal ``P0`` alone (the
  output-feedback study's ``voltage_ekf``, ``1e-2``) left the EKF 20 points off after
  17 min.
* **EKF update** [decision, measured]: ``ekf_iterations = 3`` Gauss-Newton iterations
  (the iterated EKF). With the single linearization the EKF with parameter estimation
  was 2.53 points off from 10 min on in the 63 A/m^2 charge (its first updates moved
  the estimate only part of the way and pushed ``Ds_p`` to 0.43 of the model's); with
  3 iterations 0.63 / 0.07 points (10: 0.64 / 0.07).
* **Open loop.** The estimator watches the plant under a fixed current profile
  (``open_profile``: 1C pulses of 10 min with 2 min rests), not in the loop.
* **Closed loop.** Formulation V (SOC tracking, V <= 4.2 V, eta_plating >= 0) at the
  study's ``I_max`` (63 A/m^2) and in its stress case (``P2DStudy.stress``, 168 A/m^2),
  stopped at ``soc_stop = 95 %`` (the time to 95 % is the compared quantity), with full
  state feedback and with each estimator.
* **Plating-active charge** [decision, measured]: in those charges the plating bound is
  never active (plant eta_plating >= 47 mV), so the stress charge is repeated with the
  plating margin ``plating_eta_min = 50 mV`` (``eta_plating >= 50 mV``, above the 47 mV
  the state-feedback charge reaches without it, so the bound is active), state feedback
  beside the estimators with ``plating_bias`` (parameters), with the back-off on
  (case ``"plating"``) and off (``"plating-nobackoff"``, ``backoff_quantile=None``).
* **Guesses in the charges**: ``charge_guesses`` (5 %) in every charge, plus
  ``extra_charges`` (the 65 % guess in the 63 A/m^2 charge with parameter estimation).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from lionmpc.studies.p2d import P2DStudy

#: the issue's targets (issue 11): SOC error after 10 min and at the end [SOC points],
#: plant plating overpotential floor [V], plant voltage ceiling [V], time to 95 % SOC
#: relative to full state feedback [-]
TARGETS = {"soc_err_10min": 2.0, "soc_err_end": 1.0, "eta_min_V": -2e-3, "V_max_V": 4.205,
           "t95_rel": 0.10}

#: when the SOC error "after 10 min" is measured from [s]
T_SETTLE_S = 600.0

#: the estimators' defaults: initial std along the SOC direction [SOC points], process
#: noise along it [points^2 per interval], diagonal floors of P0 and Q_w [model units^2],
#: MHE horizon [samples]
SIGMA_SOC, Q_SOC, P0_FLOOR, Q_FLOOR, MHE_N = 30.0, 0.0, 1e-2, 1e-6, 10

#: Gauss-Newton iterations of the EKF's update (1: the plain EKF; see docs/estimation.md)
EKF_ITERATIONS = 3


#: the charge cases: base (I_max), stress (stress_I_max), plating (stress with the
#: plating margin) with the back-off on / off
CASES = ("base", "stress", "plating", "plating-nobackoff")


@dataclass(frozen=True)
class EstimationStudy:
    """Settings of ``lionmpc reproduce estimation``.

    Attributes:
        soc0: the plant's start SOC (rested) [%].
        soc_guesses: the estimators' initial SOC [%] in the open-loop runs (each gives
            a run).
        charge_guesses: the same for the charges [decision: 5 % only, the guess below
            the plant, with which the controller believes the cell emptier than it is
            and charges harder: the safety-relevant direction; both guesses converged
            to the same estimate within 5-10 min in every run measured].
        v_noise: voltage measurement noise (std) [V].
        estimators: estimator kinds (``"ekf"``, ``"mhe"``; a kind whose module is not
            installed is reported and skipped, see :func:`~.estimators.available`).
        bias: bias-removal kinds per estimator (``"none"`` and the kinds of
            :mod:`lionmpc.estimation.augment`).
        sigma_soc: initial standard deviation of the estimate along the SOC direction
            [SOC points].
        q_soc: process noise along the SOC direction [SOC points^2 per interval].
        p0_floor, q_floor: diagonal parts of ``P0`` and ``Q_w`` [model units^2, > 0: the
            MHE needs them positive definite].
        mhe_N: the MHE's horizon [samples].
        ekf_iterations: Gauss-Newton iterations of the EKF's update (``1``: the plain
            EKF, ``> 1``: the iterated EKF; ``ExtendedKalmanFilter(iterations=)``).
        open_profile: the open-loop current profile: (duration [s], current as a
            multiple of the plant's 1C current) segments, repeated until ``t_open``.
        t_open: length of the open-loop runs [s].
        charges: of :data:`CASES`: ``"base"`` (the study's I_max), ``"stress"``
            (stress_I_max), ``"plating"`` (stress_I_max with ``eta_plating >=
            plating_eta_min``), ``"plating-nobackoff"`` (the same without back-off).
        plating_eta_min: the plating margin of the plating cases [V].
        plating_bias: the bias-removal kinds of the estimators in the plating cases.
        extra_charges: (case, bias, guess [%]) charges beside ``charge_guesses``, for
            every estimator.
        t_charge: longest closed-loop charge [s].
        soc_stop: a charge stops once the plant SOC reaches this [%].
        seed: seed of the measurement noise (the same for every run).
        t_settle: the "SOC error after 10 min" is the largest error from this time on [s].
        modes: ``"open"`` and/or ``"charge"``: which runs to make.
        state_feedback: make the full-state-feedback charges (the t95 reference).
        p2d: the cells, discretization and NMPC settings (``P2DStudy``; its ``soc0``,
            ``soc_stop`` and ``t_max`` are set from this study).
    """

    soc0: float = 35.0
    soc_guesses: tuple[float, ...] = (5.0, 65.0)
    charge_guesses: tuple[float, ...] = (5.0,)
    v_noise: float = 2e-3
    estimators: tuple[str, ...] = ("ekf", "mhe")
    bias: tuple[str, ...] = ("none", "parameters")
    sigma_soc: float = SIGMA_SOC
    q_soc: float = Q_SOC
    p0_floor: float = P0_FLOOR
    q_floor: float = Q_FLOOR
    mhe_N: int = MHE_N
    ekf_iterations: int = EKF_ITERATIONS
    open_profile: tuple[tuple[float, float], ...] = ((600.0, 1.0), (120.0, 0.0))
    t_open: float = 1200.0
    charges: tuple[str, ...] = CASES
    plating_eta_min: float = 0.05
    plating_bias: tuple[str, ...] = ("parameters",)
    extra_charges: tuple[tuple[str, str, float], ...] = (("base", "parameters", 65.0),)
    t_charge: float = 2400.0
    soc_stop: float = 95.0
    seed: int = 0
    t_settle: float = T_SETTLE_S
    modes: tuple[str, ...] = ("open", "charge")
    state_feedback: bool = True
    p2d: P2DStudy = dataclasses.field(default_factory=P2DStudy)

    def __post_init__(self) -> None:
        if not (np.isfinite(self.soc0) and 0.0 < self.soc0 < 100.0):
            raise ValueError(f"EstimationStudy.soc0 must be in (0, 100) %, got {self.soc0!r}")
        if not self.soc_guesses or any(not (np.isfinite(g) and 0.0 <= g <= 100.0)
                                       for g in self.soc_guesses):
            raise ValueError("EstimationStudy.soc_guesses must be one or more SOCs in "
                             f"[0, 100] %, got {self.soc_guesses!r}")
        for name in ("v_noise", "sigma_soc", "p0_floor", "q_floor", "t_open", "t_charge",
                     "t_settle"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0):
                raise ValueError(f"EstimationStudy.{name} must be finite and > 0, got {v!r}")
        if not (np.isfinite(self.q_soc) and self.q_soc >= 0):
            raise ValueError(f"EstimationStudy.q_soc must be >= 0, got {self.q_soc!r}")
        if not self.estimators or not set(self.estimators) <= {"ekf", "mhe"}:
            raise ValueError("EstimationStudy.estimators must name one or more of 'ekf', "
                             f"'mhe', got {self.estimators!r}")
        if not self.bias:
            raise ValueError("EstimationStudy.bias must name one or more bias-removal kinds "
                             "('none' for none)")
        if not self.charge_guesses or any(not (np.isfinite(g) and 0.0 <= g <= 100.0)
                                          for g in self.charge_guesses):
            raise ValueError("EstimationStudy.charge_guesses must be one or more SOCs in "
                             f"[0, 100] %, got {self.charge_guesses!r}")
        if not self.modes or not set(self.modes) <= {"open", "charge"}:
            raise ValueError("EstimationStudy.modes must be 'open' and/or 'charge', got "
                             f"{self.modes!r}")
        if not set(self.charges) <= set(CASES):
            raise ValueError(f"EstimationStudy.charges must be of {', '.join(CASES)}, got "
                             f"{self.charges!r}")
        if not (np.isfinite(self.plating_eta_min) and -0.1 <= self.plating_eta_min <= 0.2):
            raise ValueError("EstimationStudy.plating_eta_min must be in [-0.1, 0.2] V, got "
                             f"{self.plating_eta_min!r}")
        for c, _b, g in self.extra_charges:
            if c not in CASES or not (np.isfinite(g) and 0.0 <= g <= 100.0):
                raise ValueError("EstimationStudy.extra_charges must be (case of "
                                 f"{', '.join(CASES)}, bias, guess in [0, 100] %), got "
                                 f"{self.extra_charges!r}")
        if int(self.ekf_iterations) != self.ekf_iterations or self.ekf_iterations < 1:
            raise ValueError("EstimationStudy.ekf_iterations must be an integer >= 1, got "
                             f"{self.ekf_iterations!r}")
        if self.mhe_N < 1:
            raise ValueError(f"EstimationStudy.mhe_N must be >= 1 sample, got {self.mhe_N}")
        if not self.open_profile or any(d <= 0 or not np.isfinite(c) or c < 0
                                        for d, c in self.open_profile):
            raise ValueError("EstimationStudy.open_profile must be (duration [s] > 0, "
                             f"C-rate >= 0) segments, got {self.open_profile!r}")
        if not 0.0 < self.soc_stop <= 100.0:
            raise ValueError(f"EstimationStudy.soc_stop must be in (0, 100] %, got "
                             f"{self.soc_stop!r}")
        if self.soc_stop <= self.soc0:
            raise ValueError(f"EstimationStudy.soc_stop ({self.soc_stop:g} %) must be above "
                             f"soc0 ({self.soc0:g} %)")
        object.__setattr__(self, "p2d", dataclasses.replace(
            self.p2d, soc0=float(self.soc0), soc_stop=float(self.soc_stop),
            t_max=float(self.t_charge)))

    @classmethod
    def quick(cls, **changes: object) -> EstimationStudy:
        """Smoke-test settings (``--quick``): the EKF alone without bias removal, one
        guess (5 %), a 4 min open-loop run, 3-step charges at 63 A/m^2 only, the "after
        10 min" SOC error taken from 2 min on. The numbers are not the study's."""
        base: dict[str, object] = {"soc_guesses": (5.0,), "estimators": ("ekf",),
                                   "bias": ("none",),
                                   "t_open": 240.0, "charges": ("base",), "t_charge": 90.0,
                                   "extra_charges": (),
                                   "t_settle": 120.0}
        base.update(changes)
        return cls(**base)  # type: ignore[arg-type]

    def open_current(self, t: float) -> float:
        """The open-loop profile's current at time ``t`` [A/m^2] (held over a sample)."""
        one_c = float(self.p2d.plant.params.one_c_current)
        period = sum(d for d, _ in self.open_profile)
        s = t % period
        for d, c in self.open_profile:
            if s < d:
                return c * one_c
            s -= d
        return self.open_profile[-1][1] * one_c

    def charge_study(self, case: str) -> P2DStudy:
        """The P2D settings of the charge ``case`` (of :data:`CASES`)."""
        if case == "stress":
            return self.p2d.stress()
        if case.startswith("plating"):
            return self.p2d.stress(eta_min=float(self.plating_eta_min))
        return self.p2d

    @staticmethod
    def backoff(case: str) -> bool:
        """Whether the controller backs its bounds off by the estimate's covariance in
        ``case`` (all but ``"plating-nobackoff"``)."""
        return not case.endswith("nobackoff")

    def case_head(self, case: str) -> str:
        """The run-name head of a charge case: ``charge63``, ``charge168``,
        ``plating168``, ``plating168nobackoff``."""
        i = float(self.charge_study(case).I_max)
        if case.startswith("plating"):
            return f"plating{i:.0f}" + ("" if self.backoff(case) else "nobackoff")
        return f"charge{i:.0f}"

    def settings(self) -> dict[str, object]:
        """The settings as plain data (for the summary JSON)."""
        out: dict[str, object] = {f.name: getattr(self, f.name)
                                  for f in dataclasses.fields(self) if f.name != "p2d"}
        out["p2d"] = self.p2d.settings()
        out["targets"] = dict(TARGETS)
        return out
