"""P2D model studies of the paper's appendix: convergence (Fig. A1) and model vs plant (Fig. A2).

Each function writes a PNG and a CSV into ``out_dir`` and returns a small summary dict.
Both use a 3C charge of a rested cell from SOC 0 % to its upper cut-off ``v_max``
(the paper's cell: 63 A/m^2 to 4.2 V; the current rule of
:mod:`lionmpc.studies.p2d.cells`: the paper's number for its cell, 3C of the set's 1C
current for any other). Voltages are compared from t >= 30 s: the first seconds after
the current step from SOC 0 % are very stiff (U_n is steep at theta_n = 0.006 for the
paper's cell) and depend on the radial resolution (SPEC section 3, numerical notes).

Any P2D parameter set can be studied (``lionmpc reproduce p2d-model --params``): the
convergence study on the plant's set; the model-plant comparison between the plant's
and the controller model's sets (the paper's cell: Table AIII against Table AIV), not
run when the controller model is the plant's own set (nothing to compare).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from lionmpc.models.p2d import P2DCell, P2DDiscretization, P2DParameters, simulate_cc
from lionmpc.studies.p2d.cells import PAPER_CONTROLLER, CellSet, CellSource, derived_setting

T_COMPARE = 30.0  # s: compare curves from here on


def charge_current(params: P2DParameters, c_rate: float | None = None) -> float:
    """The study's charge current [A/m^2]: ``c_rate`` times the cell's 1C current; by
    default 63 for the paper's cell, else 3C."""
    return float(derived_setting(CellSet.load(params), "I_max", c_rate))


def _t_max(params: P2DParameters, current: float) -> float:
    """Time limit of a charge [s]: 1.5 times the time to pass the capacity, at least
    1 h (the charges stop at ``v_max`` well before)."""
    return max(3600.0, 1.5 * 3600.0 * params.one_c_current / current)


def _charge(cell: P2DCell, dt_out: float = 5.0, c_rate: float | None = None) -> Any:
    p = cell.params
    current = charge_current(p, c_rate)
    return simulate_cc(cell, current, 0.0, v_max=p.v_max, t_max=_t_max(p, current),
                       dt_out=dt_out)


def _common_grid(sols: list[Any], dt: float = 5.0) -> np.ndarray:
    t_end = min(float(s.t[-1]) for s in sols)
    return np.arange(T_COMPARE, t_end + 1e-9, dt)


def convergence_study(
    n_values: tuple[int, ...] = (1, 2, 3, 4, 5), solid: str = "full", n_r: int = 10,
    params: P2DParameters | None = None, c_rate: float | None = None,
) -> dict[str, Any]:
    """Run the 3C charge for each number of collocation points ``N`` (all regions).

    Returns ``{"solutions": {N: P2DSolution}, "cells": {N: P2DCell}, "t": grid [s],
    "dV_max": {N: max |V_N - V_Nmax| [V] on t >= 30 s}, "deta_max": {...} [V]}``.
    """
    params = params or P2DParameters()
    cells = {n: P2DCell(params, P2DDiscretization.uniform(n, solid=solid, n_r=n_r))
             for n in n_values}
    sols = {n: _charge(c, c_rate=c_rate) for n, c in cells.items()}
    t = _common_grid(list(sols.values()))
    ref = sols[max(n_values)]
    v_ref = np.interp(t, ref.t, ref.V)
    e_ref = np.interp(t, ref.t, ref.eta_plating)
    dV = {n: float(np.max(np.abs(np.interp(t, s.t, s.V) - v_ref))) for n, s in sols.items()}
    de = {n: float(np.max(np.abs(np.interp(t, s.t, s.eta_plating) - e_ref)))
          for n, s in sols.items()}
    return {"solutions": sols, "cells": cells, "t": t, "dV_max": dV, "deta_max": de}


def run_convergence(out_dir: str | Path, solid: str = "full",
                    params: P2DParameters | None = None,
                    c_rate: float | None = None) -> dict[str, Any]:
    """Paper Fig. A1: voltage, plating overpotential and end-of-charge electrolyte profile
    for N = 1..5 collocation points per region. Writes ``p2d_convergence.png`` and
    ``p2d_convergence.csv`` (time series) and ``p2d_convergence_profiles.csv``."""
    from lionmpc.plotting import pyplot

    plt = pyplot()
    import pandas as pd

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    params = params or P2DParameters()
    res = convergence_study(solid=solid, params=params, c_rate=c_rate)
    sols, cells = res["solutions"], res["cells"]
    fig, axes = plt.subplots(1, 3, figsize=(13, 4))
    frames = []
    prof_rows = []
    for n, s in sols.items():
        axes[0].plot(s.t, s.V, label=f"N = {n}")
        axes[1].plot(s.t, s.eta_plating, label=f"N = {n}")
        pr = cells[n].profiles(s.x[-1], s.z[-1], float(s.I_app[-1]))
        axes[2].plot(pr["x"] * 1e6, pr["c"], "o-", ms=3, label=f"N = {n}")
        df = s.to_frame()[["Time [s]", s.labels["V"], s.labels["eta_plating"]]].copy()
        df.insert(0, "N", n)
        frames.append(df)
        prof_rows.append(pd.DataFrame({"N": n, "x [m]": pr["x"],
                                       "Electrolyte concentration [mol.m-3]": pr["c"]}))
    axes[0].set(xlabel="Time [s]", ylabel="Cell voltage [V]")
    axes[1].set(xlabel="Time [s]", ylabel="Lithium plating overpotential [V]")
    axes[2].set(xlabel="x [um]", ylabel="Electrolyte concentration at end [mol.m-3]")
    for ax in axes:
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=8)
    fig.suptitle(f"P2D convergence, {charge_current(params, c_rate):.4g} A/m2 charge from SOC 0 % "
                 f"({solid} solid model)")
    fig.tight_layout()
    png = out / "p2d_convergence.png"
    fig.savefig(png, dpi=120)
    plt.close(fig)
    csv = out / "p2d_convergence.csv"
    pd.concat(frames).to_csv(csv, index=False)
    pd.concat(prof_rows).to_csv(out / "p2d_convergence_profiles.csv", index=False)
    return {
        "png": str(png), "csv": str(csv),
        "dV_max_vs_N5 [V]": res["dV_max"], "deta_max_vs_N5 [V]": res["deta_max"],
        "t_end [s]": {n: float(s.t[-1]) for n, s in sols.items()},
    }


def run_model_plant(out_dir: str | Path, n: int = 3, plant: CellSource = "paper",
                    model: CellSource | None = None,
                    c_rate: float | None = None) -> dict[str, Any]:
    """Paper Fig. A2: plant against controller model (default Table AIII against Table
    AIV; ``model=None``: Table AIV for the paper's plant, else an error, since a cell
    compared with itself shows nothing) at the study's charge current.

    Writes ``p2d_model_plant.png`` and ``p2d_model_plant.csv``.
    """
    from lionmpc.plotting import pyplot

    plt = pyplot()
    import pandas as pd

    plant_set = CellSet.load(plant, "plant")
    if model is None:
        if not plant_set.is_paper:
            raise ValueError("run_model_plant: give the controller model's set (model=) "
                             "for a plant that is not the paper's cell")
        model = PAPER_CONTROLLER
    model_set = CellSet.load(model, "model")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    disc = P2DDiscretization.uniform(n)
    if plant_set.is_paper and model_set.source == PAPER_CONTROLLER:
        names = ("plant (Table AIII)", "model (Table AIV)")
    else:
        names = (f"plant ({plant_set.label})", f"model ({model_set.label})")
    # both charged at the plant's current to the plant's cut-off (the controller's
    # model is used inside the plant's window)
    current, v_max = charge_current(plant_set.params, c_rate), plant_set.params.v_max
    t_max = _t_max(plant_set.params, current)
    runs = {name: simulate_cc(P2DCell(s.params, disc), current, 0.0, v_max=v_max,
                              t_max=t_max, dt_out=5.0)
            for name, s in zip(names, (plant_set, model_set), strict=True)}
    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    frames = []
    for name, s in runs.items():
        axes[0].plot(s.t, s.V, label=name)
        axes[1].plot(s.t, s.eta_plating, label=name)
        df = s.to_frame()
        df.insert(0, "Case", name)
        frames.append(df)
    axes[0].set(xlabel="Time [s]", ylabel="Cell voltage [V]")
    axes[1].set(xlabel="Time [s]", ylabel="Lithium plating overpotential [V]")
    for ax in axes:
        ax.grid(True, alpha=0.3)
        ax.legend()
    fig.suptitle(f"Model-plant mismatch, {current:.4g} A/m2 charge from SOC 0 %")
    fig.tight_layout()
    png = out / "p2d_model_plant.png"
    fig.savefig(png, dpi=120)
    plt.close(fig)
    csv = out / "p2d_model_plant.csv"
    pd.concat(frames).to_csv(csv, index=False)
    plant, model = runs.values()
    t = _common_grid([plant, model])
    dv = np.interp(t, model.t, model.V) - np.interp(t, plant.t, plant.V)
    return {
        "png": str(png), "csv": str(csv),
        "t_v_max plant [s]": float(plant.t[-1]), "t_v_max model [s]": float(model.t[-1]),
        "max |V_model - V_plant| [V]": float(np.max(np.abs(dv))),
    }


__all__ = ["convergence_study", "run_convergence", "run_model_plant"]


def reproduce_p2d_model(out_dir: str | Path, plant: CellSource = "paper",
                        model: CellSource | None = None,
                        c_rate: float | None = None) -> dict[str, Any]:
    """Figs. A1 (convergence, full radial solid model) and A2 (model vs plant) with a
    markdown summary ``p2d-model-summary.md`` in ``out_dir``; its header names the
    cells. ``plant``/``model``: the parameter sets (default the paper's; ``model=None``
    is Table AIV for the paper's plant; for another plant Fig. A2 is then not run and
    the summary says so). ``c_rate``: the charge current as a C-rate of the plant
    (default: 63 A/m^2 for the paper's cell, else 3C)."""
    from lionmpc.studies._report import markdown_table, write_text

    out = Path(out_dir)
    plant_set = CellSet.load(plant, "plant")
    if model is None and plant_set.is_paper:
        model = PAPER_CONTROLLER
    model_set = None if model is None else CellSet.load(model, "model")
    p = plant_set.params
    current = charge_current(p, c_rate)
    conv = run_convergence(out, solid="full", params=p, c_rate=c_rate)
    mp = (run_model_plant(out, plant=plant_set, model=model_set, c_rate=c_rate)
          if model_set is not None else None)
    rows = [[n, f"{conv['dV_max_vs_N5 [V]'][n] * 1e3:.2f}",
             f"{conv['deta_max_vs_N5 [V]'][n] * 1e3:.2f}", f"{conv['t_end [s]'][n]:.1f}"]
            for n in sorted(conv["dV_max_vs_N5 [V]"])]
    cells = f"Plant cell: {plant_set.describe()}.\n"
    if model_set is None:
        cells += ("Controller model: none given (--model-params): the model-plant "
                  "comparison (Fig. A2) was not run.\n")
    else:
        cells += (f"Controller model: {model_set.describe()}.\n"
                  f"Fig. A2: max |V_model - V_plant| = "
                  f"{mp['max |V_model - V_plant| [V]'] * 1e3:.1f} mV (from t = "
                  f"{T_COMPARE:g} s).\n")
    text = ("# P2D model: convergence (Fig. A1) and model-plant mismatch (Fig. A2)\n\n"
            + cells + "\n"
            f"{current:.4g} A/m2 ({current / p.one_c_current:.3g}C) charge from SOC 0 % to "
            f"{p.v_max:g} V, full radial solid model; differences against N = 5, from "
            f"t >= {T_COMPARE:g} s.\n\n"
            + markdown_table(["N per region", "max |dV| [mV]", "max |d eta_plating| [mV]",
                              f"time to {p.v_max:g} V [s]"], rows))
    write_text(out / "p2d-model-summary.md", text)
    return {"convergence": conv, "model_plant": mp, "plant": plant_set.record(),
            "model": model_set.record() if model_set is not None else None}
