"""Figures of closed-loop and open-loop runs (Matplotlib, imported lazily, Agg backend).

Margin axes [decision]: a quantity that matters by its distance to a bound close to the
data's minimum (the lithium plating overpotential against ``eta >= 0``) is drawn on an
axis from just below ``min(data minimum, bound)`` to a few tens of mV above
``max(data minimum, bound)`` (:func:`margin_axis_range`), with the bound as a line, not
on the 0-800 mV autoscaled axis of a whole charge, on which the last few mV of margin
cannot be seen. The HTML report (:mod:`lionmpc.report`) uses the same range.
"""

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


#: how far above ``max(data minimum, bound)`` a margin axis reaches [V]
MARGIN_HEADROOM_V = 0.03
#: smallest padding below ``min(data minimum, bound)`` of a margin axis [V]
MARGIN_PAD_V = 0.002
#: output names (and labels) drawn on a margin axis by :func:`plot_closed_loop`
MARGIN_OUTPUTS = ("eta_plating", "Lithium plating overpotential [V]")


def margin_axis_range(values: Any, bound: float, headroom: float = MARGIN_HEADROOM_V,
                      pad: float = MARGIN_PAD_V) -> tuple[float, float]:
    """Axis limits that show the margin of ``values`` to a lower ``bound``.

    From ``min(min(values), bound) - max(pad, 10 % of the span)`` to
    ``max(min(values), bound) + headroom`` (values' units; defaults in V: 2 mV and 30
    mV). Both the bound and the data minimum are inside; data far above the bound lie
    above the axis (zoom out or autoscale to see them). Non-finite values are ignored;
    without finite values the range is around the bound.
    """
    v = np.asarray(values, dtype=float).ravel()
    v = v[np.isfinite(v)]
    vmin = float(v.min()) if v.size else float(bound)
    b = float(bound) if np.isfinite(bound) else vmin
    lo, hi = min(vmin, b), max(vmin, b) + headroom
    return lo - max(pad, 0.1 * (hi - lo)), hi


def margin_axis(ax: Any, values: Any, bound: float, scale: float = 1.0,
                headroom: float = MARGIN_HEADROOM_V, pad: float = MARGIN_PAD_V,
                label: str | None = "bound") -> tuple[float, float]:
    """Set a Matplotlib axis to :func:`margin_axis_range` and draw the bound as a dashed
    line. ``values``, ``bound``, ``headroom`` and ``pad`` in the data's units (V);
    ``scale`` converts them to the plotted units (1e3 for an axis in mV). Returns the
    limits set (plotted units)."""
    lo, hi = margin_axis_range(values, bound, headroom, pad)
    ax.set_ylim(lo * scale, hi * scale)
    ax.axhline(bound * scale, ls="--", color="k", lw=0.9, label=label)
    return lo * scale, hi * scale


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
        bounds: output name -> (lower, upper) drawn as dashed lines. An output in
            :data:`MARGIN_OUTPUTS` with a finite lower bound (the plating overpotential)
            gets a margin axis (:func:`margin_axis`; see the module docstring).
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
        margin = (name in MARGIN_OUTPUTS or labels.get(name) in MARGIN_OUTPUTS) and \
            lo is not None and np.isfinite(lo)
        if margin:
            data = np.concatenate([np.ravel(r.output(name, dense=True)) for r in runs.values()])
            margin_axis(a, data, float(lo), label=None)
        for b in (lo, hi):
            if b is not None and np.isfinite(b) and not (margin and b == lo):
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
