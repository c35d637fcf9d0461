"""The result of a P2D protocol: :class:`P2DSolution`, and the recorder that builds it."""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from lionmpc._validation import frame_to_csv
from lionmpc.models.p2d.model import P2DCell
from lionmpc.models.p2d.simulate.events import (
    REASON_FAILED,
    REASON_INTERRUPTED,
    REASON_WORK,
    is_domain,
)


@dataclass
class P2DSolution:
    """Time series of one simulation.

    Attributes:
        t: output times [s].
        outputs: every model output at the output times (name -> array), e.g. ``"V"``
            [V], ``"SOC"`` [%], ``"eta_plating"`` [V], ``"I_app"`` [A/m^2].
        labels: output name -> display name with units.
        x: differential states at the output times, shape ``(len(t), nx)``.
        z: algebraic states of the current-controlled model, ``(len(t), nz)``.
        reason: why the simulation stopped (``"t_max"``, ``"v_max reached"``,
            ``"v_min reached"``, ``"i_cut reached"``, ``"end of profile"``,
            ``"domain: ..."``, ``"work limit: ..."``, ``"integrator failure ..."``,
            ``"interrupted by SIGINT"``).
        protocol: ``"cc"``, ``"cv"``, ``"cccv"`` or ``"profile"``.
        events: ``(time [s], reason)`` of each segment switch or stop.
        stats: work counters: ``"integrator_calls"`` (IDAS calls),
            ``"integrator_failures"`` (calls that failed and were retried on shorter
            steps or ended the run), ``"output_points"``.
    """

    t: np.ndarray
    outputs: dict[str, np.ndarray]
    labels: dict[str, str]
    x: np.ndarray
    z: np.ndarray
    reason: str
    protocol: str
    events: list[tuple[float, str]] = field(default_factory=list)
    stats: dict[str, int] = field(default_factory=dict)

    @property
    def I_app(self) -> np.ndarray:
        """Applied current density [A/m^2] (positive charges)."""
        return self.outputs["I_app"]

    @property
    def V(self) -> np.ndarray:
        """Cell voltage [V]."""
        return self.outputs["V"]

    @property
    def SOC(self) -> np.ndarray:
        """State of charge [%]."""
        return self.outputs["SOC"]

    @property
    def eta_plating(self) -> np.ndarray:
        """Lithium plating overpotential at x = lp + ls [V]."""
        return self.outputs["eta_plating"]

    @property
    def final_state(self) -> tuple[np.ndarray, np.ndarray]:
        """``(x, z)`` at the last output time."""
        return self.x[-1].copy(), self.z[-1].copy()

    @property
    def charge_passed(self) -> float:
        """Charge passed into the cell, trapezoidal ``int I_app dt`` [C/m^2]."""
        return float(np.trapezoid(self.I_app, self.t))

    @property
    def interrupted(self) -> str | None:
        """``"SIGINT"`` / ``"SIGTERM"`` if the run was stopped by that signal, else None."""
        if self.reason.startswith(REASON_INTERRUPTED):
            return self.reason[len(REASON_INTERRUPTED):].strip()
        return None

    @property
    def complete(self) -> bool:
        """True if the protocol ran to one of its own ends (a cut-off, ``t_max``, the
        end of the profile or a domain stop); False if it was interrupted, hit the
        work limit or the integrator failed inside the domain (a truncated run)."""
        return self.interrupted is None and not self.reason.startswith(
            (REASON_WORK, REASON_FAILED))

    def metadata(self) -> dict[str, Any]:
        """What a reader of the CSV needs to know about the run (the JSON sidecar)."""
        return {
            "protocol": self.protocol,
            "reason": self.reason,
            "complete": self.complete,
            "interrupted": self.interrupted,
            "domain_stop": is_domain(self.reason),
            "t_end_s": float(self.t[-1]) if len(self.t) else None,
            "events": [{"t_s": float(t), "reason": r} for t, r in self.events],
            "stats": dict(self.stats),
        }

    def to_frame(self) -> Any:
        """A ``pandas.DataFrame`` with unit-carrying columns (``"Time [s]"``, ...)."""
        import pandas as pd

        data = {"Time [s]": self.t}
        for key in ("I_app", "V", "SOC", "eta_plating"):
            data[self.labels[key]] = self.outputs[key]
        for key, val in self.outputs.items():
            data.setdefault(self.labels.get(key, key), val)
        return pd.DataFrame(data)

    def to_csv(self, path: str | Path, *, sidecar: bool = True,
               extra: dict[str, Any] | None = None) -> Path:
        """Write :meth:`to_frame` to ``path`` (CSV); returns the path.

        With ``sidecar`` the :meth:`metadata` (stop reason, completeness, events,
        work counters, plus ``extra``) go to the JSON file of the same stem, so a
        truncated run is never mistaken for a finished one.
        """
        path = frame_to_csv(self.to_frame(), path)
        if sidecar:
            meta = {"csv": path.name, **self.metadata(), **(extra or {})}
            path.with_suffix(".json").write_text(json.dumps(meta, indent=2) + "\n",
                                                 encoding="utf-8")
        return path

    def plot(self, axes: Sequence[Any] | None = None) -> Any:
        """Plot current, voltage, SOC and plating overpotential vs time (4 axes)."""
        import matplotlib.pyplot as plt

        if axes is None:
            fig, axes = plt.subplots(4, 1, sharex=True, figsize=(6, 8))
        else:
            fig = axes[0].figure
        from lionmpc.plotting import margin_axis

        for ax, key in zip(axes, ("I_app", "V", "SOC", "eta_plating"), strict=True):
            ax.plot(self.t, self.outputs[key])
            ax.set_ylabel(self.labels[key].replace(" [", "\n["))
            ax.grid(True, alpha=0.3)
        # the plating overpotential near 0 V (lithium plates below it), not its full range
        margin_axis(axes[3], self.outputs["eta_plating"], 0.0)
        axes[-1].set_xlabel("Time [s]")
        return fig


class Recorder:
    """Accumulates output points across segments, and the work counters."""

    def __init__(self, cell: P2DCell) -> None:
        self.cell = cell
        self.names = cell.dae.output_names
        self.t: list[float] = []
        self.y: list[np.ndarray] = []
        self.x: list[np.ndarray] = []
        self.z: list[np.ndarray] = []
        self.events: list[tuple[float, str]] = []
        self.calls = 0
        self.failures = 0

    def add(self, t: np.ndarray, y: np.ndarray, x: np.ndarray, z: np.ndarray) -> None:
        nz = self.cell.layout.nz
        self.t.extend(np.atleast_1d(t).tolist())
        self.y.extend(np.atleast_2d(y))
        self.x.extend(np.atleast_2d(x))
        self.z.extend(np.atleast_2d(z)[:, :nz])

    def solution(self, reason: str, protocol: str) -> P2DSolution:
        Y = np.array(self.y)
        outputs = {n: Y[:, i] for i, n in enumerate(self.names)}
        dae = self.cell.dae
        return P2DSolution(
            t=np.array(self.t), outputs=outputs,
            labels={n: dae.label(n) for n in self.names}, x=np.array(self.x),
            z=np.array(self.z), reason=reason, protocol=protocol, events=list(self.events),
            stats={"integrator_calls": self.calls, "integrator_failures": self.failures,
                   "output_points": len(self.t)},
        )
