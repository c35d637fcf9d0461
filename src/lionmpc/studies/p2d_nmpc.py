"""P2D NMPC studies: paper Formulations IV-VI (Figs. 4-6), CC-CV, and a plating stress test.

Every run is closed loop against a mismatched plant (Table AIV): the controller's
model has ``Ds_p = 2.4e-14`` and ``k_p = 7.567e-10``, the plant has Table AIII. Full
state feedback from a rested cell at SOC 0 %.

Formulations (SPEC.md section 4), Q = 1, R = 0, 2.8 <= V <= 4.2 V, 0 <= I_app <= I_max:

* IV: ``min sum (SOC_k - 100)^2``, p = 4, m = 1, dt = 30 s.
* V: IV plus ``eta_plating(k) >= eta_min`` (default 0) at the anode-separator interface.
* VI: ``min sum (V_k - V_set,k)^2`` (servo), p = 3, m = 2, dt = 30 s, bounds and plating
  constraint as V, ``V_set`` from :func:`voltage_setpoint`.

Model fidelity [decision]: the plant resolves the particles radially
(``solid="full"``, the accuracy reference); the controller uses the fast
two-parameter solid model with the same through-plane collocation (3 points per
region, the paper's OC = 3), fed through :class:`~lionmpc.estimation.state_map.
P2DStateMap`. The simultaneous transcription (direct collocation, IPOPT) is
the default because it is the faster one at equal accuracy
(``benchmarks/bench_p2d_nmpc.py`` times both).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from lionmpc._validation import frame_to_csv
from lionmpc.control import NMPC, ClosedLoopResult, NMPCConfig, run_closed_loop
from lionmpc.estimation.state_map import P2DStateMap
from lionmpc.models.p2d import P2DCell, P2DDiscretization, P2DParameters, simulate_cccv
from lionmpc.models.p2d.simulate import DEFAULT_OPTIONS
from lionmpc.models.simulator import Simulator
from lionmpc.studies._report import fmt_time, markdown_table, median_time, write_text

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
        I_max: upper current bound [A/m^2] (63 = ~3C; the stress study uses 168).
        V_min, V_max: voltage bounds [V].
        eta_min: plating margin: ``eta_plating >= eta_min`` [V] in Formulations V, VI.
        soc0: initial SOC of the rested cell [%].
        dt: sampling time [s].
        n_points: collocation points per region (plant and model).
        plant_solid, model_solid: solid-diffusion model of plant and controller.
        plant_n_r, model_n_r: radial collocation points (``solid="full"``).
        transcription, solver: NMPC transcription and NLP solver.
        t_max: longest charge [s]; charges also stop at ``soc_stop`` [%].
        soc_stop: stop the charge once the plant SOC reaches this [%].
        substeps: plant output points per interval (constraint checks between samples).
        soft_penalty: L1 penalty weight on output-bound slacks (per V).
        i_cut: CV cut-off current of the CC-CV baseline [A/m^2].
        collocation_degree, collocation_elements, warm_start: simultaneous transcription
            settings (one Radau element of degree 2 per 30 s interval: the closed loop
            matches degree 3 to 1e-3 % SOC; see tests/studies).
        m_charge: control horizon of Formulations IV and V (the paper: 1; the stress
            study also runs m = p = 4).
        output_correction: offset-free constraint handling of the NMPC (see
            :class:`~lionmpc.control.problem.NMPCConfig`). ``"off"`` as in the paper for
            Formulations IV-VI (no plant violation at 63 A/m^2); the stress study uses
            ``"prediction"`` [decision]: without it the mismatched model lets the plant
            exceed 4.2 V by up to 41 mV at 8C with m = p = 4.
    """

    I_max: float = 63.0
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
    substeps: int = 3
    soft_penalty: float = 1e6
    i_cut: float = 1.0
    collocation_degree: int = 2
    collocation_elements: int = 1
    warm_start: str = "shift"
    m_charge: int = 1
    output_correction: str = "off"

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
        # cost_scale brings the NLP objective to O(1): (SOC error in %)^2 ~ 1e4 and
        # (voltage error in V)^2 ~ 1e-2 at the start of a charge
        if formulation in ("IV", "V"):
            return NMPCConfig(p=4, m=self.m_charge, controlled="SOC", setpoint=100.0,
                              cost_scale=1e-4, **common)
        if formulation == "VI":
            return NMPCConfig(p=3, m=2, controlled="V", setpoint=voltage_setpoint,
                              cost_scale=1e2, **common)
        raise ValueError(f"formulation must be 'IV', 'V' or 'VI', got {formulation!r}")


@dataclass
class ChargeRun:
    """One charge on the plant, NMPC or CC-CV, as plain time series.

    Attributes:
        name: run name (also the CSV file stem).
        t: times [s]; I_app [A/m^2] (over [t_k, t_k+1) for NMPC); V [V]; SOC [%];
        eta_plating [V] (plant, dense), setpoint (or None).
        closed_loop: the :class:`ClosedLoopResult` for NMPC runs, else None.
        t_sim_call: median time of one plant simulation call over dt [s] (NMPC runs).
    """

    name: str
    t: np.ndarray
    I_app: np.ndarray
    V: np.ndarray
    SOC: np.ndarray
    eta_plating: np.ndarray
    setpoint: np.ndarray | None = None
    closed_loop: ClosedLoopResult | None = None
    t_sim_call: float = float("nan")

    def time_to_soc(self, level: float) -> float:
        """First time [s] the plant SOC reaches ``level`` [%], linearly interpolated
        between output points (NaN if never)."""
        idx = np.nonzero(level <= self.SOC)[0]
        if not idx.size:
            return float("nan")
        i = int(idx[0])
        if i == 0:
            return float(self.t[0])
        s0, s1, t0, t1 = self.SOC[i - 1], self.SOC[i], self.t[i - 1], self.t[i]
        return float(t0 + (level - s0) / (s1 - s0) * (t1 - t0))

    def summary(self) -> dict[str, float]:
        """Charging metrics: times to 80/95/99 % SOC [s], min plating overpotential [V]
        and time spent below zero [s], max voltage [V], charge passed [Ah/m^2]."""
        dt = np.diff(self.t)
        neg = self.eta_plating[1:] < 0
        current = self.I_app[: len(dt)]
        return {"t80_s": self.time_to_soc(80.0), "t95_s": self.time_to_soc(95.0),
                "t99_s": self.time_to_soc(99.0), "final_SOC": float(self.SOC[-1]),
                "eta_min_V": float(self.eta_plating.min()),
                "t_eta_negative_s": float(dt[neg].sum()), "V_max_V": float(self.V.max()),
                "charge_Ah_m2": float(np.sum(current * dt) / 3600.0),
                "duration_s": float(self.t[-1])}

    def to_frame(self) -> Any:
        """pandas DataFrame with unit-carrying columns (NMPC runs: one row per step)."""
        import pandas as pd

        if self.closed_loop is not None:
            return self.closed_loop.to_frame()
        cols = {"Time [s]": self.t, "Applied current density [A.m-2]": self.I_app,
                "Plant Cell voltage [V]": self.V, "Plant State of charge [%]": self.SOC,
                "Plant Lithium plating overpotential [V]": self.eta_plating}
        return pd.DataFrame(cols)


def _from_closed_loop(name: str, res: ClosedLoopResult, t_sim: float) -> ChargeRun:
    # dense plant trajectory, with the input held over each interval
    k = np.minimum(np.searchsorted(res.t, res.t_dense, side="right") - 1, len(res.t) - 1)
    k = np.maximum(k, 0)
    sp = res.setpoint[k, 0] if res.controlled == ("V",) else None
    return ChargeRun(name=name, t=res.t_dense, I_app=res.u[k, 0],
                     V=res.output("V", dense=True), SOC=res.output("SOC", dense=True),
                     eta_plating=res.output("eta_plating", dense=True), setpoint=sp,
                     closed_loop=res, t_sim_call=t_sim)


def run_nmpc(
    study: P2DStudy, formulation: str, name: str | None = None, progress: bool = False,
    n_steps: int | None = None, cells: tuple[P2DCell, P2DCell] | None = None,
) -> ChargeRun:
    """Closed-loop charge with Formulation IV, V or VI; stops at ``soc_stop`` (IV, V)."""
    plant_cell, model_cell = cells or study.cells()
    ctrl = NMPC(model_cell.dae, study.config(formulation))
    plant = Simulator(plant_cell.dae, study.dt, DEFAULT_OPTIONS, substeps=study.substeps)
    x0, z0 = plant_cell.initial_state(study.soc0)
    steps = n_steps or round(study.t_max / study.dt)
    stop: Callable[[dict[str, float]], bool] | None = None
    if formulation in ("IV", "V"):
        def stop(y: dict[str, float]) -> bool:
            return y["SOC"] >= study.soc_stop
    res = run_closed_loop(ctrl, plant, x0, z0, steps, u0=0.0,
                          estimator=P2DStateMap(plant_cell, model_cell),
                          stop=stop, progress=progress, desc=f"Formulation {formulation}")
    x_mid = res.x[len(res.x) // 2]
    z_mid = res.z[len(res.z) // 2]
    u_mid = res.u[len(res.u) // 2]
    t_sim = median_time(lambda: plant.step(x_mid, z_mid, u_mid), repeats=10)
    return _from_closed_loop(name or f"formulation-{formulation}", res, t_sim)


def run_nmpc_output_feedback(
    study: P2DStudy, soc_guess: float = 20.0, v_noise: float = 1e-3, Q_w: float = 1e-6,
    name: str = "formulation-IV-ekf", cells: tuple[P2DCell, P2DCell] | None = None,
    n_steps: int = 90, seed: int = 0,
) -> tuple[ChargeRun, np.ndarray]:
    """Formulation IV with *output feedback*: an EKF on the controller's model estimates
    the state from the measured voltage only (noise ``v_noise`` [V] std), starting from
    a wrong initial SOC ``soc_guess`` [%] (the plant starts at ``study.soc0``).

    Returns the run and the estimated SOC at each step [%].
    """
    from lionmpc.estimation.ekf import ExtendedKalmanFilter

    plant_cell, model_cell = cells or study.cells()
    dae = model_cell.dae
    xs = model_cell.layout.x_slices()
    lb, ub = np.full(dae.nx, 1e-4), np.full(dae.nx, 1 - 1e-4)  # stoichiometries
    for key in ("c_p", "c_s", "c_n"):  # electrolyte c / c0
        lb[xs[key]], ub[xs[key]] = 1e-3, 10.0
    xg, zg = model_cell.initial_state(soc_guess)
    ekf = ExtendedKalmanFilter(dae, study.dt, ["V"], Q_w=Q_w, R_v=v_noise**2, x0=xg, z0=zg,
                               P0=1e-2, options=DEFAULT_OPTIONS, x_lb=lb, x_ub=ub)
    x0, z0 = plant_cell.initial_state(study.soc0)
    plant = Simulator(plant_cell.dae, study.dt, DEFAULT_OPTIONS, substeps=study.substeps)
    res = run_closed_loop(NMPC(dae, study.config("IV")), plant, x0, z0, n_steps, u0=0.0,
                          estimator=ekf, measurement_noise={"V": v_noise}, seed=seed,
                          stop=lambda y: y["SOC"] >= study.soc_stop)
    u_prev = np.vstack([[0.0], res.u[:-1]])
    soc_hat = np.array([dae.evaluate_outputs(xh, dae.consistent_algebraic(xh, u, zg), u)["SOC"]
                        for xh, u in zip(res.x_hat, u_prev, strict=True)])
    return _from_closed_loop(name, res, float("nan")), soc_hat


def run_cccv(study: P2DStudy, name: str = "cccv", plant_cell: P2DCell | None = None
             ) -> ChargeRun:
    """CC at ``I_max`` to ``V_max``, then CV at ``V_max`` until ``i_cut`` or SOC stop."""
    plant_cell = plant_cell or study.cells()[0]
    sol = simulate_cccv(plant_cell, study.I_max, v_max=study.V_max, soc0=study.soc0,
                        i_cut=study.i_cut, t_max=study.t_max, dt_out=study.dt / study.substeps)
    return ChargeRun(name=name, t=sol.t, I_app=sol.I_app, V=sol.V, SOC=sol.SOC,
                     eta_plating=sol.outputs["eta_plating"])


def plot_charges(runs: list[ChargeRun], path: Path, title: str, study: P2DStudy) -> None:
    """Current, voltage, SOC and plating overpotential vs time, runs overlaid."""
    from lionmpc.plotting import pyplot

    plt = pyplot()

    fig, ax = plt.subplots(4, 1, figsize=(7, 9), sharex=True)
    for run in runs:
        t = run.t / 60.0
        ax[0].plot(t, run.I_app, label=run.name, drawstyle="steps-post")
        ax[1].plot(t, run.V, label=run.name)
        if run.setpoint is not None:
            ax[1].plot(t, run.setpoint, ":", color="gray", label=f"{run.name} setpoint")
        ax[2].plot(t, run.SOC, label=run.name)
        ax[3].plot(t, run.eta_plating * 1e3, label=run.name)
    ax[1].axhline(study.V_max, ls="--", color="k", lw=0.8)
    ax[3].axhline(study.eta_min * 1e3, ls="--", color="k", lw=0.8)
    ax[0].set_ylabel("Current density [A.m-2]")
    ax[1].set_ylabel("Cell voltage [V]")
    ax[2].set_ylabel("State of charge [%]")
    ax[3].set_ylabel("Plating overpotential [mV]")
    ax[3].set_xlabel("Time [min]")
    for a in ax:
        a.grid(alpha=0.3)
    ax[0].legend(fontsize=8)
    ax[1].legend(fontsize=7)
    ax[0].set_title(title)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=130)
    plt.close(fig)


def summary_table(runs: list[ChargeRun]) -> str:
    """Markdown table of :meth:`ChargeRun.summary` per run."""
    def f(v: float, fmt: str) -> str:
        return "never" if not np.isfinite(v) else format(v, fmt)

    rows = []
    for run in runs:
        s = run.summary()
        rows.append([run.name, f(s["t80_s"], ".0f"), f(s["t95_s"], ".0f"), f(s["t99_s"], ".0f"),
                     f"{s['final_SOC']:.2f}", f"{s['eta_min_V'] * 1e3:.1f}",
                     f"{s['t_eta_negative_s']:.0f}", f"{s['V_max_V']:.4f}",
                     f"{s['charge_Ah_m2']:.2f}"])
    return markdown_table(["run", "t to 80 % [s]", "t to 95 % [s]", "t to 99 % [s]",
                           "final SOC [%]", "min eta_plating [mV]", "time eta < 0 [s]",
                           "max V [V]", "charge [Ah/m2]"], rows)


def timing_table(runs: dict[str, ChargeRun]) -> str:
    """Paper Table III for our code: per formulation, NMPC step and simulation call."""
    rows = []
    for form, run in runs.items():
        res = run.closed_loop
        if res is None:
            continue
        tm = res.timing()
        paper_opt, paper_sim = PAPER_TIMES_S.get(form, (np.nan, np.nan))
        rows.append([form, f"{res.n_steps}", fmt_time(tm["median"]), fmt_time(tm["max"]),
                     f"{paper_opt:.0f} s", f"{paper_opt / tm['median']:.0f}x",
                     fmt_time(run.t_sim_call), f"{paper_sim} s",
                     f"{paper_sim / run.t_sim_call:.0f}x", f"{res.wall_time:.2f} s",
                     f"{int(res.fallback.sum())}"])
    return markdown_table(["formulation", "steps", "median NMPC step", "max NMPC step",
                           "paper step", "speed-up", "simulation call (dt)", "paper sim",
                           "speed-up", "whole closed loop", "fallback steps"], rows)


def violation_table(runs: list[ChargeRun], study: P2DStudy) -> str:
    """How often and by how much the *plant* violated V_max and eta_plating >= eta_min."""
    rows = []
    for run in runs:
        res = run.closed_loop
        if res is None:
            v_over = max(run.V.max() - study.V_max, 0.0)
            e_under = max(study.eta_min - run.eta_plating.min(), 0.0)
            rows.append([run.name, f"{v_over * 1e3:.2f}", "-", f"{e_under * 1e3:.2f}", "-", "-"])
            continue
        v = res.violation("V", upper=study.V_max)
        e = res.violation("eta_plating", lower=study.eta_min)
        rows.append([run.name, f"{v['max_above'] * 1e3:.2f}", f"{v['fraction'] * 100:.1f}",
                     f"{e['max_below'] * 1e3:.2f}", f"{e['fraction'] * 100:.1f}",
                     f"{max(float(np.nanmax(res.max_slack)), 0.0) * 1e3:.2f}"])
    return markdown_table(["run", "max V above V_max [mV]", "points above [%]",
                           "max eta below eta_min [mV]", "points below [%]",
                           "max slack used [mV]"], rows)


def plating_findings(cccv: ChargeRun, form_iv: ChargeRun, stress: list[ChargeRun]) -> str:
    """A paragraph comparing our plating results with the paper's claim (from the data)."""
    def neg(run: ChargeRun) -> str:
        s = run.summary()
        if s["eta_min_V"] < 0:
            return (f"goes negative (min {s['eta_min_V'] * 1e3:.2f} mV, "
                    f"{s['t_eta_negative_s']:.0f} s below zero)")
        return f"stays positive (min {s['eta_min_V'] * 1e3:.2f} mV)"

    lines = ["\n## Where the plating constraint binds\n",
             "The paper reports eta_plating < 0 under CC-CV and Formulation IV at 63 A/m2. "
             "With the Table AIII parameters as printed (and validated against PyBaMM's DFN) "
             f"we find: CC-CV at 63 A/m2 {neg(cccv)}; Formulation IV {neg(form_iv)}.",
             "Stress study at 168 A/m2: " + "; ".join(f"{r.name} {neg(r)}" for r in stress)
             + ".",
             "With the paper's tuning (p = 4, m = 1) one move is held for 120 s, so the "
             "controller tapers the current before the 4.2 V bound and, at 168 A/m2, before "
             "the anode surface saturates; with m = p = 4 it keeps the maximum current longer "
             "and the plating constraint of Formulation V is what keeps eta_plating >= 0.",
             "The stress runs use the one-step prediction-error output correction "
             "(output_correction='prediction'): without it the mismatched model "
             "under-predicts the 8C voltage by ~40 mV within an interval and the plant "
             "exceeds 4.2 V by up to 41 mV (m = p = 4)."]
    return "\n".join(lines) + "\n"


def output_feedback_findings(run: ChargeRun, est_err: np.ndarray, full: ChargeRun) -> str:
    """A paragraph on the EKF run: SOC estimation error [%] and the final plant SOC."""
    k = len(est_err) // 3
    return ("\n## Output feedback (the paper's future work)\n\n"
            "Formulation IV with an extended Kalman filter on the controller's model, "
            "measuring only the cell voltage (1 mV noise), from an initial SOC guess of 20 % "
            f"(true 0 %): SOC estimation error {abs(est_err[0]):.1f} % at t = 0, at most "
            f"{np.max(np.abs(est_err[k:])):.1f} % from t = {run.closed_loop.t[k]:.0f} s, "
            f"{est_err[-1]:+.1f} % at the end; final plant SOC {run.SOC[-1]:.1f} % (full "
            f"state feedback: {full.SOC[-1]:.1f} %). The remaining bias comes from the "
            "model-plant mismatch (Table AIV kinetics and diffusion): with the voltage as the "
            "only measurement the filter reads the model's lower overpotential as a higher "
            "SOC.\n")


def reproduce_p2d(out: Path, progress: bool = True, study: P2DStudy | None = None) -> dict:
    """Figs. 4-6, the stress study, CSVs, summary, violation and timing tables."""
    out = Path(out)
    study = study or P2DStudy()
    cells = study.cells()
    runs: dict[str, ChargeRun] = {}
    for form in ("IV", "V", "VI"):
        n = round(VI_DURATION_S / study.dt) if form == "VI" else None
        runs[form] = run_nmpc(study, form, progress=progress, cells=cells, n_steps=n)
    cccv = run_cccv(study, plant_cell=cells[0])
    stress = dataclasses.replace(study, I_max=168.0, output_correction="prediction")
    stress_m4 = dataclasses.replace(stress, m_charge=4)
    stress_runs = [run_cccv(stress, "stress-cccv", plant_cell=cells[0]),
                   run_nmpc(stress, "IV", "stress-formulation-IV", progress, cells=cells),
                   run_nmpc(stress, "V", "stress-formulation-V", progress, cells=cells),
                   run_nmpc(stress_m4, "IV", "stress-formulation-IV-m4", progress, cells=cells),
                   run_nmpc(stress_m4, "V", "stress-formulation-V-m4", progress, cells=cells)]
    ekf_run, soc_hat = run_nmpc_output_feedback(study, cells=cells)
    all_runs = [runs["IV"], runs["V"], runs["VI"], cccv, *stress_runs, ekf_run]
    for run in all_runs:
        frame_to_csv(run.to_frame(), out / f"{run.name}.csv")
    plot_charges([runs["IV"], cccv], out / "fig4-formulation-IV-vs-cccv.png",
                 "Formulation IV (SOC tracking, 2.8-4.2 V) vs CC-CV, 63 A/m2", study)
    plot_charges([runs["V"], runs["IV"], cccv], out / "fig5-formulation-V-plating.png",
                 "Formulation V (plus eta_plating >= 0) vs IV and CC-CV", study)
    plot_charges([runs["VI"]], out / "fig6-formulation-VI-servo.png",
                 "Formulation VI: voltage servo tracking", study)
    plot_charges(stress_runs, out / "stress-168A.png",
                 "Stress study: I_max = 168 A/m2 (~8C)", stress)
    plot_charges([runs["IV"], ekf_run], out / "output-feedback-ekf.png",
                 "Formulation IV: full state feedback vs EKF on the voltage (SOC guess 20 %)",
                 study)
    soc_true = ekf_run.closed_loop.output("SOC")
    est_err = soc_hat - soc_true
    vi = runs["VI"].closed_loop
    err = vi.output("V") - vi.setpoint[:, 0]
    rms_vi = float(np.sqrt(np.mean(err[10:] ** 2)))
    text = (f"# P2D NMPC studies\n\nPlant: Table AIII, {study.plant_solid} solid model "
            f"(n_r = {study.plant_n_r}); controller: Table AIV, {study.model_solid} solid "
            f"model (n_r = {study.model_n_r}); {study.n_points} collocation points per region;"
            f" {study.transcription} transcription ({study.solver}).\n\n"
            "## Charging summary (plant)\n\n" + summary_table(all_runs) +
            "\n## Constraint violations in the plant (dense, between samples)\n\n" +
            violation_table(all_runs, study) +
            f"\nFormulation VI voltage tracking RMS error (from t = 300 s): "
            f"{rms_vi * 1e3:.1f} mV (the 3.85 V step down is below the open-circuit "
            "voltage there and unreachable with I_app >= 0)\n"
            + plating_findings(cccv, runs["IV"], stress_runs)
            + output_feedback_findings(ekf_run, est_err, runs["IV"]))
    write_text(out / "p2d-summary.md", text)
    write_text(out / "p2d-timing.md", "# P2D NMPC timing (this machine; paper Table III)\n\n"
               + timing_table(runs))
    return {"runs": {r.name: r.summary() for r in all_runs}, "rms_VI_V": rms_vi,
            "timing": {k: r.closed_loop.timing() for k, r in runs.items()}}
