"""Figures of closed-loop and open-loop runs (Matplotlib, imported lazily, Agg backend)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np


def pyplot() -> Any:
    """``matplotlib.pyplot`` on the non-interactive Agg backend (files, no screen)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_closed_loop(
    runs: Mapping[str, Any],
    outputs: Sequence[str],
    *,
    inputs: Sequence[str] = (),
    bounds: Mapping[str, tuple[float, float]] | None = None,
    time_unit: str = "s",
    title: str | None = None,
    path: str | Path | None = None,
    axes: Sequence[Any] | None = None,
) -> Any:
    """Stack of panels, one per input and output, every run overlaid.

    Args:
        runs: label -> :class:`~lionmpc.control.loop.ClosedLoopResult` (or any object
            with ``t``, ``u``, ``t_dense``, ``output(name, dense)``, ``controlled``,
            ``setpoint``, ``output_labels``, ``input_names``).
        outputs: output names to plot (dense plant trajectories).
        inputs: input names to plot as steps (default: all inputs of the first run).
        bounds: output name -> (lower, upper) drawn as dashed lines.
        time_unit: ``"s"``, ``"min"`` or ``"h"``.
        path: save the figure there (PNG) when given.
        axes: existing axes to draw into (one per panel), else a new figure.
    Returns the Matplotlib figure.
    """
    plt = pyplot()
    first = next(iter(runs.values()))
    inputs = list(inputs) or list(first.input_names)
    n = len(inputs) + len(outputs)
    scale = {"s": 1.0, "min": 60.0, "h": 3600.0}[time_unit]
    if axes is None:
        fig, axes = plt.subplots(n, 1, figsize=(7, 2.2 * n), sharex=True, squeeze=False)
        axes = axes[:, 0]
    else:
        fig = axes[0].figure
    labels = first.output_labels
    for label, run in runs.items():
        for a, name in zip(axes, inputs, strict=False):
            j = list(run.input_names).index(name)
            t = np.append(run.t, run.t[-1] + (run.t[1] - run.t[0] if len(run.t) > 1 else 1.0))
            a.step(t / scale, np.append(run.u[:, j], run.u[-1, j]), where="post", label=label)
            a.set_ylabel(labels.get(name, name), fontsize=8)
        for a, name in zip(axes[len(inputs):], outputs, strict=True):
            a.plot(run.t_dense / scale, run.output(name, dense=True), label=label)
            if name in run.controlled:
                j = list(run.controlled).index(name)
                a.step(run.t / scale, run.setpoint[:, j], where="post", ls=":", color="gray",
                       lw=1)
            a.set_ylabel(labels.get(name, name), fontsize=8)
    for a, name in zip(axes[len(inputs):], outputs, strict=True):
        lo, hi = (bounds or {}).get(name, (None, None))
        for b in (lo, hi):
            if b is not None and np.isfinite(b):
                a.axhline(b, ls="--", color="k", lw=0.8)
    for a in axes:
        a.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    axes[-1].set_xlabel(f"Time [{time_unit}]")
    if title:
        axes[0].set_title(title)
    fig.tight_layout()
    if path is not None:
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(path, dpi=130)
        plt.close(fig)
    return fig
