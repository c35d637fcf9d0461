"""Figures of the estimation study (Matplotlib PNG, Agg backend), from the runs' tables."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from lionmpc.studies.estimation.runs import (
    COL_ETA,
    COL_ETA_HAT,
    COL_I,
    COL_INNOV,
    COL_NIS,
    COL_SOC,
    COL_SOC_HAT,
    COL_T,
    COL_V,
    STATE,
    EstimationRun,
)


def parameter_columns(run: EstimationRun) -> list[str]:
    """The per-sample columns of the run's estimated parameters/disturbances."""
    return [c for c in run.parameters if c in run.steps]


def _finish(fig, ax, ylabels: tuple[str, ...], title: str, path: Path, ncol: int = 1
            ) -> None:
    """Label the stacked axes (time in minutes on the last), grid, legend and title,
    and save."""
    for a, label in zip(ax, ylabels, strict=True):
        a.set_ylabel(label)
        a.grid(alpha=0.3)
    ax[-1].set_xlabel("Time [min]")
    ax[0].legend(fontsize=6, ncol=ncol)
    ax[0].set_title(title)
    _save(fig, path)


def _save(fig, path: Path) -> None:
    from lionmpc.plotting import pyplot

    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    pyplot().close(fig)


def plot_estimates(runs: list[EstimationRun], path: Path, title: str) -> None:
    """Estimated vs plant SOC, SOC error, estimated vs plant eta_plating, voltage
    innovation and NIS per sample, runs overlaid."""
    from lionmpc.plotting import pyplot

    plt = pyplot()
    fig, ax = plt.subplots(5, 1, figsize=(7.5, 11), sharex=True)
    for i, r in enumerate(runs):
        s, c = r.steps, f"C{i % 10}"
        t = s[COL_T].to_numpy(dtype=float) / 60.0
        if i == 0 or r.mode == "charge":
            ax[0].plot(t, s[COL_SOC], color="k" if r.mode == "open" else c, lw=1.2,
                       label="plant" if r.mode == "open" else f"{r.name} plant")
        ax[0].plot(t, s[COL_SOC_HAT], "--", color=c, label=f"{r.name} estimate")
        ax[1].plot(t, s[COL_SOC_HAT] - s[COL_SOC], color=c, label=r.name)
        ax[2].plot(t, s[COL_ETA] * 1e3, color=c, lw=1.2)
        ax[2].plot(t, s[COL_ETA_HAT] * 1e3, "--", color=c)
        if COL_INNOV in s:
            ax[3].plot(t, s[COL_INNOV] * 1e3, color=c)
        if COL_NIS in s:
            ax[4].semilogy(t, np.maximum(s[COL_NIS].to_numpy(dtype=float), 1e-6), ".-",
                           color=c, ms=3)
    for lim in (2.0, -2.0):
        ax[1].axhline(lim, ls=":", color="gray", lw=0.8)
    ax[1].set_ylim(-10, 10)
    ax[4].axhline(1.0, ls=":", color="gray", lw=0.8)
    _finish(fig, ax, ("SOC [%]", "SOC error [points]\n(clipped to +-10)",
                      "eta_plating [mV]\n(plant solid, est. dashed)", "innovation V [mV]",
                      "NIS [-]"), title, path, ncol=2)


def plot_parameters(runs: list[EstimationRun], path: Path,
                    reference: dict[str, tuple[float, float]] | None = None) -> bool:
    """The estimated parameters/disturbances per sample (one panel each; ``reference``:
    column -> (plant value, model value), drawn as black dashed and gray dotted lines);
    False (no file) when no run estimates any."""
    cols = list(dict.fromkeys(c for r in runs for c in parameter_columns(r)))
    if not cols:
        return False
    from lionmpc.plotting import pyplot

    plt = pyplot()
    fig, ax = plt.subplots(len(cols), 1, figsize=(7.5, 2.6 * len(cols) + 1), sharex=True,
                           squeeze=False)
    with_cols = [r for r in runs if parameter_columns(r)]
    for j, col in enumerate(cols):
        for i, r in enumerate(with_cols):
            if col in r.steps:
                ax[j, 0].plot(r.steps[COL_T] / 60.0, r.steps[col], color=f"C{i % 10}",
                              label=r.name)
        if reference and col in reference:
            plant, model = reference[col]
            ax[j, 0].axhline(plant, ls="--", color="k", lw=1.0, label="plant")
            ax[j, 0].axhline(model, ls=":", color="gray", lw=1.0, label="model (prior)")
        ax[j, 0].set_ylabel(col.removeprefix("Estimator "), fontsize=7)
        ax[j, 0].grid(alpha=0.3)
    ax[0, 0].legend(fontsize=6, ncol=2)
    ax[-1, 0].set_xlabel("Time [min]")
    _save(fig, path)
    return True


def plot_charges(runs: list[EstimationRun], path: Path, title: str, V_max: float) -> None:
    """Current, plant voltage, plant (solid) and estimated (dashed) SOC, and plant
    eta_plating on the dense trajectory, charges overlaid."""
    from lionmpc.plotting import margin_axis, pyplot

    plt = pyplot()
    fig, ax = plt.subplots(4, 1, figsize=(7.5, 9.5), sharex=True)
    for i, r in enumerate(runs):
        c, d = f"C{i % 10}", r.dense
        t = d[COL_T].to_numpy(dtype=float) / 60.0
        lw = 2.0 if r.estimator == STATE else 1.0
        ax[0].plot(t, d[COL_I], color=c, lw=lw, label=r.name)
        ax[1].plot(t, d[COL_V], color=c, lw=lw)
        ax[2].plot(t, d[COL_SOC], color=c, lw=lw)
        if r.estimator != STATE:
            ax[2].plot(r.steps[COL_T] / 60.0, r.steps[COL_SOC_HAT], "--", color=c, lw=0.8)
        ax[3].plot(t, d[COL_ETA] * 1e3, color=c, lw=lw)
    ax[1].axhline(V_max, ls="--", color="k", lw=0.8)
    margin_axis(ax[3], np.concatenate([r.dense[COL_ETA].to_numpy(dtype=float)
                                       for r in runs]), 0.0, scale=1e3)
    _finish(fig, ax, ("Current density [A.m-2]", "Cell voltage [V]",
                      "SOC [%] (estimate dashed)", "Plating overpotential [mV]"), title, path)
