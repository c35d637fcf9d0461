"""Settings of the P2D control studies: :class:`P2DStudy` and the Formulation VI setpoint.

Formulations (SPEC.md section 4), Q = 1, R = 0, V_min <= V <= V_max, 0 <= I_app <= I_max
(the paper's cell: 2.8-4.2 V, 63 A/m^2):

* IV: ``min sum (SOC_k - 100)^2``, p = 4, m = 1, dt = 30 s.
* V: IV plus ``eta_plating(k) >= eta_min`` (default 0) at the anode-separator interface.
* VI: ``min sum (V_k - V_set,k)^2`` (servo), p = 3, m = 2, dt = 30 s, bounds and plating
  constraint as V, ``V_set`` from :func:`voltage_setpoint` (the paper's 2.8-4.2 V
  window; another window gets it mapped linearly, :class:`ScaledSetpoint`).

The cells [decision]: any P2D parameter sets for the plant and the controller's model
(``plant_params``, ``model_params``: a shipped set's name, a file, or a
:class:`~lionmpc.models.p2d.P2DParameters`); the voltage window, the SOC window and the
current settings follow the plant's set (:mod:`lionmpc.studies.p2d.cells`). The
defaults are the paper's: plant Table AIII (``"paper"``), controller model Table AIV
(``"paper-controller"``); a plant that is not the paper's cell gets its own set as the
controller's model unless ``model_params`` is given.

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
from typing import Any

import numpy as np

from lionmpc.control import NMPCConfig
from lionmpc.models.p2d import P2DCell, P2DDiscretization
from lionmpc.studies.p2d.cells import (
    C_RATES,
    PAPER_CONTROLLER,
    CellSet,
    CellSource,
    FromCell,
    derived_setting,
)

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


#: the voltage window the paper's setpoint is written for [V]
PAPER_WINDOW = (2.8, 4.2)


@dataclass(frozen=True)
class ScaledSetpoint:
    """:func:`voltage_setpoint` mapped linearly from the paper's 2.8-4.2 V window onto
    ``[V_min, V_max]`` [V] [decision]: the same steps and ramps at the same relative
    positions in the window (4.10 V, 0.1 V below the paper's upper bound, becomes
    ``V_max - 0.1 (V_max - V_min) / 1.4``), so that the servo tracks voltages the cell
    can reach under charge, never the paper cell's volts on another cell.

    Attributes:
        V_min, V_max: the window [V].
    """

    V_min: float
    V_max: float

    def __call__(self, t: float) -> float:
        lo, hi = PAPER_WINDOW
        return self.V_min + (voltage_setpoint(t) - lo) * (self.V_max - self.V_min) / (hi - lo)


@dataclass(frozen=True)
class P2DStudy:
    """Settings shared by the P2D control studies.

    Every setting that follows from the cell is ``None`` by default and derived from
    the plant's set when the study is built (:mod:`lionmpc.studies.p2d.cells`); the
    attribute then holds the number (a :class:`~lionmpc.studies.p2d.cells.FromCell`).
    A number given explicitly is used as given. ``dataclasses.replace`` with another
    ``plant_params`` derives the cell's settings again for the new cell (explicit
    numbers are kept).

    Attributes:
        plant_params: the plant's parameter set: a shipped set's name, a parameter file
            or a :class:`~lionmpc.models.p2d.P2DParameters` (default ``"paper"``, Table
            AIII).
        model_params: the controller model's set (same forms); ``None``: Table AIV
            (``"paper-controller"``) for the paper's plant, else the plant's own set.
            The controller gets the plant's state through
            :class:`~lionmpc.estimation.state_map.P2DStateMap` in scaled variables
            (stoichiometries, ``c / c0``): exact for the same geometry, a mapping by
            relative position for a model of another cell.
        plant, model: the loaded sets (:class:`~lionmpc.studies.p2d.cells.CellSet`,
            with source, title and digest; properties, not fields).
        I_max: upper current bound [A/m^2]; default ``c_rate`` times the plant's 1C
            current.
        stress_I_max: current bound of the stress study [A/m^2], default
            ``stress_c_rate`` times the plant's 1C current; also the upper end of the
            bracket searched for the fastest plating-free CC-CV.
        c_rate, stress_c_rate: the current limits as C-rates of the plant [1/h] when
            ``I_max``/``stress_I_max`` are not given; ``None``: 3C and 8C, except for
            the paper's cell, which keeps the paper's 63 and 168 A/m^2 (3.03C, 8.09C).
            Giving both a C-rate and its current is an error.
        V_min, V_max: voltage bounds [V]; default the plant set's cut-offs (the paper's
            cell: 2.8, 4.2). A window outside the cut-offs is refused.
        eta_min: plating margin: ``eta_plating >= eta_min`` [V] in Formulations V, VI
            (and the plating-free criterion of the CC-CV search).
        soc0: initial SOC of the rested cell [%].
        dt: sampling time [s].
        n_points: collocation points per region (plant and model).
        plant_solid, model_solid: solid-diffusion model of plant and controller.
        plant_n_r, model_n_r: radial collocation points (``solid="full"``).
        transcription, solver: NMPC transcription (``"collocation"``, ``"shooting"`` or
            ``"sqp"``: :mod:`lionmpc.control.sqp`, the same optimum in about half the
            step time; its ``rti``/``jit`` options via ``dataclasses.replace`` on
            :meth:`config`'s result) and NLP solver.
        t_max: longest charge [s] (NMPC runs: ``round(t_max / dt)`` steps; CC-CV runs:
            the simulation length); charges also stop at ``soc_stop`` [%].
        soc_stop: stop an NMPC charge once the plant SOC reaches this [%].
        vi_duration: length of the Formulation VI servo run [s].
        ekf_steps: steps of the output-feedback (EKF) run.
        substeps: plant output points per interval (constraint checks between samples;
            also the CC-CV output spacing ``dt / substeps``).
        soft_penalty: L1 penalty weight on output-bound slacks (per V).
        i_cut: CV cut-off current of the CC-CV baselines [A/m^2]; default C/20 of the
            plant (the paper's cell: 1).
        cccv_search_tol: width [A/m^2] at which the bisection for the fastest
            plating-free CC-CV stops (the bracket is ``(I_max, stress_I_max)``);
            default C/40 of the plant (the paper's cell: 0.5).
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

    plant_params: CellSource = "paper"
    model_params: CellSource | None = None
    I_max: float | None = None
    stress_I_max: float | None = None
    V_min: float | None = None
    V_max: float | None = None
    c_rate: float | None = None
    stress_c_rate: float | None = None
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
    i_cut: float | None = None
    cccv_search_tol: float | None = None
    collocation_degree: int = NMPCConfig.collocation_degree
    collocation_elements: int = NMPCConfig.collocation_elements
    warm_start: str = "shift"
    max_iter: int | None = None
    m_charge: int = 1
    output_correction: str = "off"

    def __post_init__(self) -> None:
        plant = CellSet.load(self.plant_params, "P2DStudy.plant_params")
        if self.model_params is None:
            model = CellSet.load(PAPER_CONTROLLER) if plant.is_paper else plant
        else:
            model = CellSet.load(self.model_params, "P2DStudy.model_params")
        # not dataclass fields: built from plant_params/model_params by every construction
        object.__setattr__(self, "_plant", plant)
        object.__setattr__(self, "_model", model)
        rates = {"I_max": self.c_rate, "stress_I_max": self.stress_c_rate}
        for name, rate in rates.items():
            if rate is not None and (isinstance(rate, bool) or not isinstance(
                    rate, int | float) or not (np.isfinite(rate) and rate > 0)):
                field = "c_rate" if name == "I_max" else "stress_c_rate"
                raise ValueError(f"P2DStudy.{field} must be a finite C-rate > 0 [1/h], "
                                 f"got {rate!r}")
            v = getattr(self, name)
            if rate is not None and v is not None and not isinstance(v, FromCell):
                field = "c_rate" if name == "I_max" else "stress_c_rate"
                raise ValueError(f"P2DStudy: give {name} [A/m2] or {field} [C-rate], not "
                                 f"both (got {v!r} and {rate!r})")
        for name in (*C_RATES, "V_min", "V_max"):
            v = getattr(self, name)
            key = v.key if isinstance(v, FromCell) else name
            rate = rates.get(key)
            if v is None or (isinstance(v, FromCell) and v.basis != (plant.digest, rate)):
                object.__setattr__(self, name, derived_setting(plant, key, rate))
        for name in ("I_max", "stress_I_max", "dt", "t_max", "vi_duration", "i_cut",
                     "cccv_search_tol"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int | float) or not (
                    np.isfinite(v) and v > 0):
                raise ValueError(f"P2DStudy.{name} must be finite and > 0, got {v!r}")
        if self.ekf_steps < 1 or self.substeps < 1:
            raise ValueError(f"P2DStudy.ekf_steps and substeps must be >= 1, got "
                             f"{self.ekf_steps}, {self.substeps}")
        if not self.i_cut < self.I_max:
            raise ValueError(f"P2DStudy.i_cut ({self.i_cut:g} A.m-2) must be below I_max "
                             f"({self.I_max:g} A.m-2)")
        p = plant.params
        for name in ("V_min", "V_max"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int | float) or not np.isfinite(v):
                raise ValueError(f"P2DStudy.{name} must be a finite voltage, got {v!r}")
        if not p.v_min <= self.V_min < self.V_max <= p.v_max:
            raise ValueError(
                f"P2DStudy: the voltage window V_min = {self.V_min:g} V, V_max = "
                f"{self.V_max:g} V must satisfy v_min <= V_min < V_max <= v_max with the "
                f"plant cell's cut-offs v_min = {p.v_min:g} V, v_max = {p.v_max:g} V "
                f"({plant.label})")

    @property
    def plant(self) -> CellSet:
        """The plant's loaded parameter set (with source, title and digest)."""
        return self._plant  # type: ignore[attr-defined]

    @property
    def model(self) -> CellSet:
        """The controller model's loaded parameter set."""
        return self._model  # type: ignore[attr-defined]

    def settings(self) -> dict[str, Any]:
        """The study's settings as plain data (for ``study.json`` and the summaries):
        every field with its resolved number, the cells as their records
        (:meth:`~lionmpc.studies.p2d.cells.CellSet.record`) under ``plant``/``model``."""
        out: dict[str, Any] = {"plant": self.plant.record(), "model": self.model.record()}
        for f in dataclasses.fields(self):
            if f.name not in ("plant_params", "model_params"):
                v = getattr(self, f.name)
                out[f.name] = float(v) if isinstance(v, FromCell) else v
        return out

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
        """(plant, controller model) cells of :attr:`plant` and :attr:`model`."""
        n = self.n_points
        plant = P2DCell(self.plant.params,
                        P2DDiscretization.uniform(n, solid=self.plant_solid,
                                                  n_r=self.plant_n_r), name="plant")
        model = P2DCell(self.model.params,
                        P2DDiscretization.uniform(n, solid=self.model_solid,
                                                  n_r=self.model_n_r), name="model")
        return plant, model

    def setpoint(self) -> Any:
        """The Formulation VI setpoint: :func:`voltage_setpoint` in the paper's 2.8-4.2 V
        window, else the :class:`ScaledSetpoint` of this study's window."""
        if (float(self.V_min), float(self.V_max)) == PAPER_WINDOW:
            return voltage_setpoint
        return ScaledSetpoint(float(self.V_min), float(self.V_max))

    def config(self, formulation: str) -> NMPCConfig:
        """The NMPC configuration of Formulation ``"IV"``, ``"V"`` or ``"VI"``."""
        i_max = float(self.I_max)
        bounds: dict[str, tuple[float, float]] = {"V": (float(self.V_min),
                                                        float(self.V_max))}
        if formulation in ("V", "VI"):
            bounds["eta_plating"] = (self.eta_min, np.inf)
        common = {"dt": self.dt, "Q": 1.0, "R": 0.0, "u_bounds": (0.0, i_max),
                  "output_bounds": bounds, "transcription": self.transcription,
                  "solver": self.solver, "u_scale": i_max,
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
            return NMPCConfig(p=3, m=2, controlled="V", setpoint=self.setpoint(),
                              cost_scale=1e2, **common)
        raise ValueError(f"formulation must be 'IV', 'V' or 'VI', got {formulation!r}")
