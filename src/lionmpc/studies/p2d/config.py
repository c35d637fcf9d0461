"""Settings of the P2D control studies: :class:`P2DStudy` and the Formulation VI setpoint.

Formulations (SPEC.md section 4), Q = 1, R = 0, 2.8 <= V <= 4.2 V, 0 <= I_app <= I_max:

* IV: ``min sum (SOC_k - 100)^2``, p = 4, m = 1, dt = 30 s.
* V: IV plus ``eta_plating(k) >= eta_min`` (default 0) at the anode-separator interface.
* VI: ``min sum (V_k - V_set,k)^2`` (servo), p = 3, m = 2, dt = 30 s, bounds and plating
  constraint as V, ``V_set`` from :func:`voltage_setpoint`.

Model fidelity [decision]: the plant resolves the particles radially
(``solid="full"``, n_r = 10, the accuracy reference); the controller uses Table AIV
with fewer radial points (n_r = 4) and the same through-plane collocation (3 points per
region, the paper's OC = 3), fed through
:class:`~lionmpc.estimation.state_map.P2DStateMap`. The simultaneous transcription
(direct collocation, IPOPT) is the default because it is the faster one
(``benchmarks/bench_p2d_nmpc.py`` times both).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from lionmpc.control import NMPCConfig
from lionmpc.models.p2d import P2DCell, P2DDiscretization, P2DParameters

#: length of the Formulation VI servo run [s] (the setpoint is constant after 3000 s)
VI_DURATION_S = 3600.0

#: The paper's Table III (MATLAB): one optimization call and one simulation call [s]
PAPER_TIMES_S = {"IV": (45.0, 0.8), "V": (55.0, 0.8), "VI": (65.0, 0.66)}


def voltage_setpoint(t: float) -> float:
    """Formulation VI setpoint ``V_set(t)`` [V] ([choice]: steps and ramps in 3.6-4.2 V).

    0-600 s 3.70 V; ramp to 3.90 V at 1200 s; hold to 1800 s; step down to 3.85 V
    until 2400 s; ramp to 4.10 V at 3000 s; hold 4.10 V.
    """
    if t < 600.0:
        return 3.70
    if t < 1200.0:
        return 3.70 + 0.20 * (t - 600.0) / 600.0
    if t < 1800.0:
        return 3.90
    if t < 2400.0:
        return 3.85
    if t < 3000.0:
        return 3.85 + 0.25 * (t - 2400.0) / 600.0
    return 4.10


@dataclass(frozen=True)
class P2DStudy:
    """Settings shared by the P2D control studies.

    Attributes:
        I_max: upper current bound [A/m^2] (63 = ~3C).
        stress_I_max: current bound of the stress study [A/m^2] (168 = ~8C); also the
            upper end of the bracket searched for the fastest plating-free CC-CV.
        V_min, V_max: voltage bounds [V].
        eta_min: plating margin: ``eta_plating >= eta_min`` [V] in Formulations V, VI
            (and the plating-free criterion of the CC-CV search).
        soc0: initial SOC of the rested cell [%].
        dt: sampling time [s].
        n_points: collocation points per region (plant and model).
        plant_solid, model_solid: solid-diffusion model of plant and controller.
        plant_n_r, model_n_r: radial collocation points (``solid="full"``).
        transcription, solver: NMPC transcription and NLP solver.
        t_max: longest charge [s] (NMPC runs: ``round(t_max / dt)`` steps; CC-CV runs:
            the simulation length); charges also stop at ``soc_stop`` [%].
        soc_stop: stop an NMPC charge once the plant SOC reaches this [%].
        vi_duration: length of the Formulation VI servo run [s].
        ekf_steps: steps of the output-feedback (EKF) run.
        substeps: plant output points per interval (constraint checks between samples;
            also the CC-CV output spacing ``dt / substeps``).
        soft_penalty: L1 penalty weight on output-bound slacks (per V).
        i_cut: CV cut-off current of the CC-CV baselines [A/m^2].
        cccv_search_tol: width [A/m^2] at which the bisection for the fastest
            plating-free CC-CV stops (the bracket is ``(I_max, stress_I_max)``).
        collocation_degree, collocation_elements, warm_start: simultaneous transcription
            settings, passed to :class:`~lionmpc.control.problem.NMPCConfig`; the
            defaults are NMPCConfig's (one degree-4 Radau element per 30 s: 0.18 mV
            prediction error after an 8C step, tests/control/test_p2d_prediction_accuracy.py).
        max_iter: NLP iteration limit per step (None: NMPCConfig's default).
        m_charge: control horizon of Formulations IV and V (the paper: 1; the stress
            study also runs m = p = 4).
        output_correction: offset-free constraint handling of the NMPC (see
            :class:`~lionmpc.control.problem.NMPCConfig`). ``"off"`` as in the paper for
            Formulations IV-VI (no plant violation at 63 A/m^2); the stress study uses
            ``"prediction"`` [decision]: without it the mismatched model lets the plant
            exceed 4.2 V by up to 41 mV at 8C with m = p = 4.
    """

    I_max: float = 63.0
    stress_I_max: float = 168.0
    V_min: float = 2.8
    V_max: float = 4.2
    eta_min: float = 0.0
    soc0: float = 0.0
    dt: float = 30.0
    n_points: int = 3
    plant_solid: str = "full"
    model_solid: str = "full"
    plant_n_r: int = 10
    model_n_r: int = 4
    transcription: str = "collocation"
    solver: str = "ipopt"
    t_max: float = 5400.0
    soc_stop: float = 99.5
    vi_duration: float = VI_DURATION_S
    ekf_steps: int = 90
    substeps: int = 3
    soft_penalty: float = 1e6
    i_cut: float = 1.0
    cccv_search_tol: float = 0.5
    collocation_degree: int = NMPCConfig.collocation_degree
    collocation_elements: int = NMPCConfig.collocation_elements
    warm_start: str = "shift"
    max_iter: int | None = None
    m_charge: int = 1
    output_correction: str = "off"

    def __post_init__(self) -> None:
        for name in ("I_max", "stress_I_max", "dt", "t_max", "vi_duration", "i_cut",
                     "cccv_search_tol"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0):
                raise ValueError(f"P2DStudy.{name} must be finite and > 0, got {v!r}")
        if self.ekf_steps < 1 or self.substeps < 1:
            raise ValueError(f"P2DStudy.ekf_steps and substeps must be >= 1, got "
                             f"{self.ekf_steps}, {self.substeps}")

    @classmethod
    def quick(cls, **changes: object) -> P2DStudy:
        """Short settings for smoke tests and ``lionmpc reproduce p2d --quick``: 5 min
        charges (10 NMPC steps), a 5 min servo run, 6 EKF steps. Times to 80/95/99 %
        SOC are then mostly "never"; the CC-CV search is the full one (it is cheap)."""
        base = {"t_max": 300.0, "vi_duration": 300.0, "ekf_steps": 6}
        base.update(changes)
        return cls(**base)  # type: ignore[arg-type]

    def stress(self, **changes: object) -> P2DStudy:
        """The stress-study settings: ``I_max = stress_I_max`` with the prediction-error
        output correction (see ``output_correction``)."""
        return dataclasses.replace(self, I_max=self.stress_I_max,
                                   output_correction="prediction", **changes)

    def cells(self) -> tuple[P2DCell, P2DCell]:
        """(plant, controller model) cells."""
        n = self.n_points
        plant = P2DCell(P2DParameters.table_aiv_plant(),
                        P2DDiscretization.uniform(n, solid=self.plant_solid,
                                                  n_r=self.plant_n_r), name="plant")
        model = P2DCell(P2DParameters.table_aiv_model(),
                        P2DDiscretization.uniform(n, solid=self.model_solid,
                                                  n_r=self.model_n_r), name="model")
        return plant, model

    def config(self, formulation: str) -> NMPCConfig:
        """The NMPC configuration of Formulation ``"IV"``, ``"V"`` or ``"VI"``."""
        bounds: dict[str, tuple[float, float]] = {"V": (self.V_min, self.V_max)}
        if formulation in ("V", "VI"):
            bounds["eta_plating"] = (self.eta_min, np.inf)
        common = {"dt": self.dt, "Q": 1.0, "R": 0.0, "u_bounds": (0.0, self.I_max),
                  "output_bounds": bounds, "transcription": self.transcription,
                  "solver": self.solver, "u_scale": self.I_max,
                  "soft_penalty": self.soft_penalty,
                  "collocation_degree": self.collocation_degree,
                  "collocation_elements": self.collocation_elements,
                  "warm_start": self.warm_start,
                  "output_correction": self.output_correction}
        if self.max_iter is not None:
            common["max_iter"] = self.max_iter
        # cost_scale brings the NLP objective to O(1): (SOC error in %)^2 ~ 1e4 and
        # (voltage error in V)^2 ~ 1e-2 at the start of a charge
        if formulation in ("IV", "V"):
            return NMPCConfig(p=4, m=self.m_charge, controlled="SOC", setpoint=100.0,
                              cost_scale=1e-4, **common)
        if formulation == "VI":
            return NMPCConfig(p=3, m=2, controlled="V", setpoint=voltage_setpoint,
                              cost_scale=1e2, **common)
        raise ValueError(f"formulation must be 'IV', 'V' or 'VI', got {formulation!r}")
