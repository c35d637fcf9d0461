"""Operating a :class:`~lionmpc.models.p2d.model.P2DCell`: CC, CV, CC-CV and current profiles.

Each protocol is a sequence of constant-input segments integrated by IDAS on an output
grid. The DAE is integrated in *chunks* of output intervals (one IDAS call per chunk);
after each chunk the cut-off and domain events are checked on the output grid, and the
first crossing is located inside its output interval by the Illinois (safeguarded
secant) method on the step length, re-integrating from the last output point. At every
input jump the algebraic states are re-initialized (Newton on ``g(x, z, u) = 0``).

Leaving the model's domain (electrolyte concentration or particle surface stoichiometry
at their limits, or an integrator failure there) is not an exception: the solution up
to that point is returned with a ``"domain: ..."`` termination reason.

Sign convention: ``I_app > 0`` [A/m^2] **charges** the cell.
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import casadi as ca
import numpy as np

from lionmpc._validation import check_positive, check_range, frame_to_csv
from lionmpc.models.dae import ConsistencyError, DAEModel
from lionmpc.models.p2d.model import P2DCell
from lionmpc.models.simulator import IntegratorOptions

#: Integrator settings of the protocols: IDAS, tolerances 1e-5 on the O(1) scaled
#: unknowns. Against tolerances of 1e-10 (N = 3, n_r = 10): 3C charge max |dV| 5 uV,
#: |d eta_plating| 4 uV, cut-off time to 1 ms; 1C discharge 14 uV; well below the
#: 0.5 mV spatial error, and ~25 % faster than 1e-6.
DEFAULT_OPTIONS = IntegratorOptions(
    abstol=1e-5, reltol=1e-5, max_num_steps=50000,
    extra={"disable_internal_warnings": True, "show_eval_warnings": False},
)

#: Domain limits checked as events.
C_MIN_DOMAIN = 1.0  # mol/m^3
THETA_DOMAIN = 1e-4  # stoichiometry distance from 0 and 1

# ----- termination reasons -----------------------------------------------------------------
REASON_T_MAX = "t_max"
REASON_V_MAX = "v_max reached"
REASON_V_MIN = "v_min reached"
REASON_I_CUT = "i_cut reached"
REASON_END = "end of profile"
REASON_C_ZERO = "domain: electrolyte concentration hit zero"
REASON_THETA_0 = "domain: particle surface stoichiometry hit 0"
REASON_THETA_1 = "domain: particle surface stoichiometry hit 1"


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
            ``"domain: ..."``).
        protocol: ``"cc"``, ``"cv"``, ``"cccv"`` or ``"profile"``.
        events: ``(time [s], reason)`` of each segment switch or stop.
    """

    t: np.ndarray
    outputs: dict[str, np.ndarray]
    labels: dict[str, str]
    x: np.ndarray
    z: np.ndarray
    reason: str
    protocol: str
    events: list[tuple[float, str]] = field(default_factory=list)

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

    def to_frame(self) -> Any:
        """A ``pandas.DataFrame`` with unit-carrying columns (``"Time [s]"``, ...)."""
        import pandas as pd

        data = {"Time [s]": self.t}
        for key in ("I_app", "V", "SOC", "eta_plating"):
            data[self.labels[key]] = self.outputs[key]
        for key, val in self.outputs.items():
            data.setdefault(self.labels.get(key, key), val)
        return pd.DataFrame(data)

    def to_csv(self, path: str | Path) -> Path:
        """Write :meth:`to_frame` to ``path`` (CSV); returns the path."""
        return frame_to_csv(self.to_frame(), path)

    def plot(self, axes: Sequence[Any] | None = None) -> Any:
        """Plot current, voltage, SOC and plating overpotential vs time (4 axes)."""
        import matplotlib.pyplot as plt

        if axes is None:
            fig, axes = plt.subplots(4, 1, sharex=True, figsize=(6, 8))
        else:
            fig = axes[0].figure
        for ax, key in zip(axes, ("I_app", "V", "SOC", "eta_plating"), strict=True):
            ax.plot(self.t, self.outputs[key])
            ax.set_ylabel(self.labels[key].replace(" [", "\n["))
            ax.grid(True, alpha=0.3)
        axes[-1].set_xlabel("Time [s]")
        return fig


# ----- integrators (built once per cell and setting, cached on the cell) -------------------
class _Buffered:
    """Zero-copy evaluation of a CasADi function through NumPy buffers.

    ``casadi.Function.buffer`` evaluates into preallocated arrays, which saves the
    DM <-> NumPy conversions (about 50 ns per entry, ~1.5 ms of a full P2D charge).
    Calls raise ``RuntimeError`` on failure like ordinary calls. Returned arrays are
    copies, safe to keep.
    """

    def __init__(self, f: ca.Function, inputs: list[int], outputs: list[int]) -> None:
        self.f = f  # keep the function alive as long as its buffer
        self._buf, self._eval = f.buffer()
        self._in = [np.zeros(f.size_in(i), order="F") for i in inputs]
        self._out = [np.zeros(f.size_out(i), order="F") for i in outputs]
        for i, a in zip(inputs, self._in, strict=True):
            self._buf.set_arg(i, memoryview(a.reshape(-1, order="F")))
        for i, a in zip(outputs, self._out, strict=True):
            self._buf.set_res(i, memoryview(a.reshape(-1, order="F")))

    def evaluate(self, *args: Any) -> list[np.ndarray]:
        for a, v in zip(self._in, args, strict=True):
            a[...] = np.reshape(v, a.shape, order="F") if np.size(v) == a.size else v
        self._eval()
        return [a.copy() for a in self._out]


class _ChunkIntegrator(_Buffered):
    """IDAS over one chunk: ``F(x0=, z0=, p=)`` -> ``{"xf": (nx, k), "zf": (nz, k)}``."""

    def __init__(self, F: ca.Function) -> None:
        super().__init__(F, [0, 1, 2], [F.index_out("xf"), F.index_out("zf")])

    def __call__(self, *, x0: Any, z0: Any, p: Any) -> dict[str, np.ndarray]:
        xf, zf = self.evaluate(np.ravel(x0), np.ravel(z0), np.ravel(p))
        return {"xf": xf, "zf": zf}


class _OutputsMap(_Buffered):
    """Outputs at ``k`` points: ``(X (nx, k), Z (nz, k), u) -> Y (ny, k)``."""

    def __init__(self, f: ca.Function) -> None:
        super().__init__(f, [0, 1, 2], [0])

    def __call__(self, X: Any, Z: Any, u: float) -> np.ndarray:
        return self.evaluate(X, Z, float(u))[0]


def _integrator(cell: P2DCell, dae: DAEModel, k: int, options: IntegratorOptions
                ) -> _ChunkIntegrator:
    """IDAS over the time-scaled DAE ``dx/dtau = h f`` on ``tau = 1/k..1``, ``p = [u, h]``."""
    key = ("integrator", dae.name, k, repr(options))
    F = cell._cache.get(key)
    if F is None:
        h = ca.SX.sym("h")
        dd = {"x": dae.x, "z": dae.z, "p": ca.vertcat(dae.u, h), "ode": dae.ode * h,
              "alg": dae.alg}
        grid = np.arange(1, k + 1) / k
        tf = float(grid[0]) if k == 1 else grid
        F = _ChunkIntegrator(ca.integrator(f"{dae.name}_chunk{k}", "idas", dd, 0.0, tf,
                                           options.casadi_options()))
        cell._cache[key] = F
    return F


def _outputs_map(cell: P2DCell, dae: DAEModel, k: int) -> _OutputsMap:
    key = ("outputs", dae.name, k)
    f = cell._cache.get(key)
    if f is None:
        f = _OutputsMap(dae.output_function.map(k))
        cell._cache[key] = f
    return f


Event = tuple[str, Callable[[dict[str, np.ndarray]], np.ndarray], float]
"""(reason, g(outputs) -> array, tolerance): the event fires where ``g >= 0``."""


def _domain_events() -> list[Event]:
    return [
        (REASON_C_ZERO, lambda y: C_MIN_DOMAIN - y["c_min"], 1e-3),
        (REASON_THETA_0, lambda y: THETA_DOMAIN - y["theta_surf_min"], 1e-7),
        (REASON_THETA_1, lambda y: y["theta_surf_max"] - (1.0 - THETA_DOMAIN), 1e-7),
    ]


def _domain_reason(y: dict[str, float], err: str) -> str:
    """Best guess of which domain limit an integrator failure came from."""
    if y["c_min"] < 0.05 * 1200.0:
        return REASON_C_ZERO
    if y["theta_surf_min"] < 0.01:
        return REASON_THETA_0
    if y["theta_surf_max"] > 0.99:
        return REASON_THETA_1
    return f"domain: integrator failed ({err.splitlines()[-1][:120]})"


class _Recorder:
    """Accumulates output points across segments."""

    def __init__(self, cell: P2DCell) -> None:
        self.cell = cell
        self.names = cell.dae.output_names
        self.t: list[float] = []
        self.y: list[np.ndarray] = []
        self.x: list[np.ndarray] = []
        self.z: list[np.ndarray] = []
        self.events: list[tuple[float, str]] = []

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
        )


def _ydict(names: Sequence[str], Y: np.ndarray) -> dict[str, np.ndarray]:
    return {n: Y[i] for i, n in enumerate(names)}


def _run_segment(
    cell: P2DCell, dae: DAEModel, u: float, x: np.ndarray, z: np.ndarray, t0: float,
    duration: float, dt_out: float, events: list[Event], options: IntegratorOptions,
    rec: _Recorder, chunk: int,
) -> tuple[np.ndarray, np.ndarray, float, str | None]:
    """Integrate one constant-input segment; returns ``(x, z, t, reason or None)``.

    ``z`` is the algebraic state of ``dae``; it is re-initialized for ``u`` first.
    Output points after ``t0`` are appended to ``rec`` (as current-controlled states).
    """
    names = dae.output_names
    uu = np.array([float(u)])
    try:
        z = dae.consistent_algebraic(x, uu, z)
    except ConsistencyError as err:
        return x, z, t0, f"domain: no consistent state at the new input ({err})"
    n_int = max(1, math.ceil(duration / dt_out - 1e-9))
    dt = duration / n_int
    done = 0
    t = t0
    y_prev = np.asarray(dae.output_function(x, z, uu)).ravel()
    g_prev = [ev[1](_ydict(names, y_prev)) for ev in events]
    for (reason, _, _), g in zip(events, g_prev, strict=True):
        if g >= 0:
            return x, z, t, reason
    k_next = chunk
    fail_at = math.inf  # output index at which an earlier call failed (domain left)
    while done < n_int:
        k = _round_calls(max(1, min(k_next, n_int - done, (fail_at - done) // 2)))
        F = _integrator(cell, dae, k, options)
        try:
            res = F(x0=x, z0=z, p=[u, k * dt])
            X = np.asarray(res["xf"]).reshape(-1, k)
            Z = np.asarray(res["zf"]).reshape(-1, k)
            if not (np.all(np.isfinite(X)) and np.all(np.isfinite(Z))):
                raise RuntimeError("non-finite states")
        except RuntimeError as err:
            if k > 1:  # retry with shorter calls to keep what is valid; never run into
                # the failure again (each failed IDAS call costs ~10 ms before giving up)
                fail_at = min(fail_at, done + k)
                k_next = k // 4
                continue
            return _locate_failure(cell, dae, u, x, z, t, dt, rec, str(err), options)
        Y = np.asarray(_outputs_map(cell, dae, k)(X, Z, u)).reshape(-1, k)
        yd = _ydict(names, Y)
        G = np.array([np.asarray(ev[1](yd)).ravel() for ev in events]).reshape(
            len(events), k)
        fired = np.argwhere(G >= 0)
        if fired.size:
            col = int(fired[:, 1].min())
            which = [int(i) for i in fired[fired[:, 1] == col][:, 0]]
            if col > 0:
                rec.add(t + dt * np.arange(1, col + 1), Y[:, :col].T, X[:, :col].T,
                        Z[:, :col].T)
                x, z, t = X[:, col - 1], Z[:, col - 1], t + col * dt
            ya = Y[:, col - 1] if col > 0 else y_prev
            g_a = np.array([float(events[i][1](_ydict(names, ya))) for i in which])
            located = _locate_event_dense(cell, dae, u, x, z, dt,
                                          [events[i] for i in which], options)
            if located is None:  # fall back on the iterative search
                located = _locate_event(
                    cell, dae, u, x, z, dt, [events[i] for i in which], g_a,
                    (X[:, col], Z[:, col], G[which, col]), options)
            xe, ze, he, ie = located
            ye = np.asarray(dae.output_function(xe, ze, uu)).ravel()
            rec.add(np.array([t + he]), ye[None, :], xe[None, :], ze[None, :])
            return xe, ze, t + he, events[which[ie]][0]
        rec.add(t + dt * np.arange(1, k + 1), Y.T, X.T, Z.T)
        x, z = X[:, -1], Z[:, -1]
        t += k * dt
        y_prev = Y[:, -1]
        done += k
        k_next = _next_chunk(G, k, chunk)
    return x, z, t, None


_GRAIN = 8  # IDAS call lengths are multiples of this many output intervals (few builds)


def _round_calls(n: int) -> int:
    """Round a call length down to a multiple of ``_GRAIN`` (or a power of two below it)."""
    if n >= _GRAIN:
        return n - n % _GRAIN
    return 1 << (int(n).bit_length() - 1)


def _next_chunk(G: np.ndarray, k: int, chunk: int) -> int:
    """Size of the next IDAS call: a little past the extrapolated first crossing.

    Integrating far beyond a cut-off wastes time and may leave the model's domain
    (e.g. a discharge continued past its knee), so the call length follows an
    extrapolation of the event functions over the last output intervals: quadratic
    through the last three points (the voltage is S-shaped in a charge and accelerates
    into the knee of a discharge), linear where that has no root ahead.
    """
    if k < 2:
        return min(chunk, _GRAIN)
    n = min(_steps_to_crossing(g) for g in G)
    if not math.isfinite(n):
        return chunk
    m = max(4, math.ceil(1.25 * n) + 3)
    return int(min(chunk, _GRAIN * math.ceil(m / _GRAIN)))


def _steps_to_crossing(g: np.ndarray) -> float:
    """Output intervals until ``g`` (sampled every interval, last value < 0) reaches 0."""
    lin = g[-1] - g[-2]
    n_lin = -g[-1] / lin if lin > 0 else math.inf
    if g.size < 3:
        return n_lin
    a = 0.5 * (g[-1] - 2.0 * g[-2] + g[-3])
    b = 0.5 * (g[-1] - g[-3]) + a  # derivative at the last point of a s^2 + b s + c
    c = g[-1]
    if abs(a) < 1e-14:
        return n_lin
    disc = b * b - 4.0 * a * c
    if disc < 0:
        return n_lin
    roots = [(-b - math.sqrt(disc)) / (2 * a), (-b + math.sqrt(disc)) / (2 * a)]
    ahead = [r for r in roots if r > 0]
    return min(ahead) if ahead else n_lin


_LOCATE_K = 32  # sub-intervals of the output interval that holds a crossing


def _locate_event_dense(
    cell: P2DCell, dae: DAEModel, u: float, x: np.ndarray, z: np.ndarray, dt: float,
    events: list[Event], options: IntegratorOptions,
) -> tuple[np.ndarray, np.ndarray, float, int] | None:
    """Locate the earliest crossing in ``(0, dt]`` with *one* IDAS call.

    The output interval is re-integrated with ``_LOCATE_K`` dense outputs (IDAS
    interpolates them, so this costs about one extra call, not ``_LOCATE_K``), and the
    first sub-interval (``dt / 32``, 0.3 s at 10 s outputs) where an event function
    changes sign is found. Inside it the differential state is interpolated linearly
    (smooth on that scale) and the algebraic state re-solved exactly, and the crossing
    is found by the Illinois method on the interpolation fraction, to the event
    tolerance on either side: no further IDAS calls. Returns ``(x, z, h, i)`` like
    :func:`_locate_event`, or ``None`` if the call fails or the search does not converge
    (the caller then uses :func:`_locate_event`).
    """
    F = _integrator(cell, dae, _LOCATE_K, options)
    names = dae.output_names
    uu = np.array([float(u)])
    try:
        res = F(x0=x, z0=z, p=[u, dt])
    except RuntimeError:
        return None
    X = np.asarray(res["xf"]).reshape(-1, _LOCATE_K)
    Z = np.asarray(res["zf"]).reshape(-1, _LOCATE_K)
    if not (np.all(np.isfinite(X)) and np.all(np.isfinite(Z))):
        return None
    Y = np.asarray(_outputs_map(cell, dae, _LOCATE_K)(X, Z, u)).reshape(-1, _LOCATE_K)
    yd = _ydict(names, Y)
    G = np.array([np.asarray(ev[1](yd)).ravel() for ev in events]).reshape(len(events), -1)
    y0 = np.asarray(dae.output_function(x, z, uu)).ravel()
    g0 = np.array([float(ev[1](_ydict(names, y0))) for ev in events])
    Gf = np.hstack([g0[:, None], G])  # columns: 0, dt/K, ..., dt
    fired = np.argwhere(Gf[:, 1:] >= 0)
    if not fired.size:
        return None
    col = int(fired[:, 1].min()) + 1  # first sub-point at or past a crossing
    which = [int(i) for i in fired[fired[:, 1] == col - 1][:, 0]]
    x_a = x if col == 1 else X[:, col - 2]
    z_a = z if col == 1 else Z[:, col - 2]
    x_b, z_b = X[:, col - 1], Z[:, col - 1]
    tol = np.array([ev[2] for ev in events])[which]

    def g_at(frac: float, z_guess: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        # x is smooth over the sub-interval: interpolate it, re-solve z exactly (IDAS's
        # interpolated z is only as consistent as its tolerance, coarser than the event's)
        xf = x_a + frac * (x_b - x_a)
        zf = dae.consistent_algebraic(xf, uu, z_guess)
        yf = _ydict(names, np.asarray(dae.output_function(xf, zf, uu)).ravel())
        return xf, zf, np.array([float(events[i][1](yf)) for i in which])

    try:
        lo, hi = 0.0, 1.0
        _, _, ga = g_at(0.0, z_a)
        xe, ze, ge = g_at(1.0, z_b)
        Ga, Gb = float(np.max(ga)), float(np.max(ge))
        if not Ga < 0 <= Gb:
            return None
        side = 0
        for _ in range(30):  # Illinois on the interpolation fraction
            frac = lo - Ga * (hi - lo) / (Gb - Ga)
            xm, zm, gm = g_at(frac, z_a + frac * (z_b - z_a))
            Gm = float(np.max(gm))
            if abs(Gm) <= float(np.min(tol)):  # on the crossing to the event tolerance
                xe, ze, ge, hi = xm, zm, gm, frac
                break
            if Gm >= 0:
                xe, ze, ge, hi, Gb = xm, zm, gm, frac, Gm
                if side == 1:
                    Ga /= 2.0
                side = 1
            else:
                lo, Ga = frac, Gm
                if side == -1:
                    Gb /= 2.0
                side = -1
        else:
            return None
    except ConsistencyError:
        return None
    return xe, ze, dt * (col - 1 + hi) / _LOCATE_K, which[int(np.argmax(ge))]


def _locate_event(
    cell: P2DCell, dae: DAEModel, u: float, x: np.ndarray, z: np.ndarray, dt: float,
    events: list[Event], g_a: np.ndarray, end: tuple[np.ndarray, np.ndarray, np.ndarray],
    options: IntegratorOptions,
) -> tuple[np.ndarray, np.ndarray, float, int]:
    """Locate the earliest crossing in ``(0, dt]`` (Illinois method on the step length).

    The scalar function is ``G(h) = max_i g_i(state after h)``, negative at ``h = 0``
    and ``>= 0`` at ``dt``. Returns ``(x, z, h, i)`` on the fired side (``G >= 0``), with
    ``i`` the index of the event that fired.
    """
    F1 = _integrator(cell, dae, 1, options)
    names = dae.output_names
    uu = np.array([float(u)])
    tol = np.array([ev[2] for ev in events])

    def at(h: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        r = F1(x0=x, z0=z, p=[u, h])
        xh, zh = np.asarray(r["xf"]).ravel(), np.asarray(r["zf"]).ravel()
        yd = _ydict(names, np.asarray(dae.output_function(xh, zh, uu)).ravel())
        return xh, zh, np.array([float(ev[1](yd)) for ev in events])

    xb, zb, gb = end
    best = (xb, zb, dt, int(np.argmax(gb)))
    lo, hi = 0.0, dt
    Ga, Gb = float(np.max(g_a)), float(np.max(gb))
    side = 0
    for _ in range(40):
        if hi - lo < 1e-6 or (0.0 <= Gb <= tol[best[3]]):
            break
        hm = lo - Ga * (hi - lo) / (Gb - Ga) if Gb > Ga else 0.5 * (lo + hi)
        hm = min(max(hm, lo + 1e-3 * (hi - lo)), hi - 1e-3 * (hi - lo))
        try:
            xm, zm, gm = at(hm)
            Gm = float(np.max(gm))
        except RuntimeError:  # the crossing lies before a failure: treat as fired
            xm = zm = None
            Gm = math.inf
        if Gm < 0:
            lo, Ga = hm, Gm
            if side == -1:
                Gb /= 2.0
            side = -1
        else:
            if xm is not None:
                best = (xm, zm, hm, int(np.argmax(gm)))
                hi, Gb = hm, Gm
            else:
                hi = hm
            if side == 1:
                Ga /= 2.0
            side = 1
    return best


def _locate_failure(
    cell: P2DCell, dae: DAEModel, u: float, x: np.ndarray, z: np.ndarray, t: float,
    dt: float, rec: _Recorder, err: str, options: IntegratorOptions,
) -> tuple[np.ndarray, np.ndarray, float, str]:
    """Integrator failure inside one output interval: bisect the last valid step."""
    F1 = _integrator(cell, dae, 1, options)
    uu = np.array([float(u)])
    lo, hi = 0.0, dt
    good = None
    for _ in range(12):
        hm = 0.5 * (lo + hi)
        try:
            r = F1(x0=x, z0=z, p=[u, hm])
            xm, zm = np.asarray(r["xf"]).ravel(), np.asarray(r["zf"]).ravel()
            if not (np.all(np.isfinite(xm)) and np.all(np.isfinite(zm))):
                raise RuntimeError("non-finite")
            good = (xm, zm, hm)
            lo = hm
        except RuntimeError:
            hi = hm
    if good is not None:
        xm, zm, hm = good
        ym = np.asarray(dae.output_function(xm, zm, uu)).ravel()
        rec.add(np.array([t + hm]), ym[None, :], xm[None, :], zm[None, :])
        x, z, t = xm, zm, t + hm
    y = dae.evaluate_outputs(x, z, uu)
    return x, z, t, _domain_reason(y, err)


# ----- argument checks -----------------------------------------------------------------------
def _check_voltage(cell: P2DCell, name: str, v: float | None) -> float | None:
    if v is None:
        return None
    lo, hi = cell.params.ocv_limits
    return check_range(name, v, lo, hi, lo_open=True, hi_open=True,
                       unit="V (the open-circuit voltage range of the cell)")


def _start(
    cell: P2DCell, soc0: float | None, x0: Any, z0: Any,
) -> tuple[np.ndarray, np.ndarray]:
    if not isinstance(cell, P2DCell):
        raise TypeError(f"cell must be a P2DCell, got {type(cell).__name__}")
    if x0 is not None:
        x = np.asarray(x0, dtype=float).ravel()
        if x.size != cell.dae.nx:
            raise ValueError(f"x0 has {x.size} entries, the cell has nx = {cell.dae.nx}")
        if z0 is None:
            z = cell.rest_state(0.5, 0.5)[1]
        else:
            z = np.asarray(z0, dtype=float).ravel()[: cell.layout.nz]
        return x, z
    if soc0 is None:
        raise ValueError("give soc0 [%] or an initial state x0 (and z0)")
    check_range("soc0", soc0, 0.0, 100.0, unit="%")
    return cell.initial_state(soc0)


def _common_checks(t_max: float, dt_out: float) -> None:
    check_positive("t_max", t_max, "s")
    check_positive("dt_out", dt_out, "s")


def _voltage_events(v_max: float | None, v_min: float | None) -> list[Event]:
    ev: list[Event] = []
    if v_max is not None:
        ev.append((REASON_V_MAX, lambda y, v=v_max: y["V"] - v, 1e-5))
    if v_min is not None:
        ev.append((REASON_V_MIN, lambda y, v=v_min: v - y["V"], 1e-5))
    return ev


# ----- protocols ---------------------------------------------------------------------------------
def simulate_profile(
    cell: P2DCell, durations: Sequence[float], currents: Sequence[float],
    soc0: float | None = None, *, x0: Any = None, z0: Any = None,
    v_max: float | None = None, v_min: float | None = None, dt_out: float = 10.0,
    options: IntegratorOptions | None = None, chunk: int = 64,
) -> P2DSolution:
    """Piecewise-constant current: ``currents[i]`` [A/m^2] for ``durations[i]`` [s].

    Stops early at ``v_max`` / ``v_min`` [V] or on leaving the model's domain; else
    the reason is ``"end of profile"``. Start from a rested cell at ``soc0`` [%] or
    from a given state ``(x0, z0)``.
    """
    if len(durations) != len(currents) or len(durations) == 0:
        raise ValueError("durations and currents must be non-empty and of equal length")
    for i, d in enumerate(durations):
        check_positive(f"durations[{i}]", d, "s")
    check_positive("dt_out", dt_out, "s")
    _check_voltage(cell, "v_max", v_max)
    _check_voltage(cell, "v_min", v_min)
    options = options or DEFAULT_OPTIONS
    x, z = _start(cell, soc0, x0, z0)
    rec = _Recorder(cell)
    dae = cell.dae
    u0 = float(currents[0])
    z = _record_initial(cell, dae, x, z, u0, rec)
    events = _voltage_events(v_max, v_min) + _domain_events()
    t = 0.0
    for d, cur in zip(durations, currents, strict=True):
        x, z, t, reason = _run_segment(cell, dae, float(cur), x, z, t, float(d), dt_out,
                                       events, options, rec, chunk)
        if reason is not None:
            rec.events.append((t, reason))
            return rec.solution(reason, "profile")
        rec.events.append((t, "segment end"))
    return rec.solution(REASON_END, "profile")


def _record_initial(
    cell: P2DCell, dae: DAEModel, x: np.ndarray, z: np.ndarray, u: float, rec: _Recorder,
) -> np.ndarray:
    """Record the t = 0 point, consistent with the first input (if possible)."""
    uu = np.array([u])
    with contextlib.suppress(ConsistencyError):
        z = dae.consistent_algebraic(x, uu, z)
    y = np.asarray(dae.output_function(x, z, uu)).ravel()
    rec.add(np.array([0.0]), y[None, :], x[None, :], z[None, :])
    return z


def simulate_cc(
    cell: P2DCell, I_app: float, soc0: float | None = None, *, x0: Any = None,
    z0: Any = None, v_max: float | None = None, v_min: float | None = None,
    t_max: float = 3600.0, dt_out: float = 10.0, options: IntegratorOptions | None = None,
    chunk: int = 64,
) -> P2DSolution:
    """Constant current ``I_app`` [A/m^2] (positive charges) until a cut-off or ``t_max``.

    Args:
        cell: the cell.
        I_app: applied current density [A/m^2].
        soc0: initial SOC of a rested cell [%] (or give ``x0``, ``z0``).
        v_max, v_min: voltage cut-offs [V] (inside the cell's OCV range).
        t_max: time limit [s].
        dt_out: output interval [s].
        options: integrator options (default :data:`DEFAULT_OPTIONS`).
        chunk: output intervals per IDAS call.
    """
    _common_checks(t_max, dt_out)
    sol = simulate_profile(cell, [t_max], [I_app], soc0, x0=x0, z0=z0, v_max=v_max,
                           v_min=v_min, dt_out=dt_out, options=options, chunk=chunk)
    if sol.reason == REASON_END:
        sol.reason = REASON_T_MAX
        sol.events[-1] = (sol.events[-1][0], REASON_T_MAX)
    sol.protocol = "cc"
    return sol


def _i_cut_event(i_cut: float) -> Event:
    return (REASON_I_CUT, lambda y, c=i_cut: c - np.abs(y["I_app"]), 1e-4)


def simulate_cv(
    cell: P2DCell, V: float, soc0: float | None = None, *, x0: Any = None, z0: Any = None,
    i_cut: float | None = None, t_max: float = 3600.0, dt_out: float = 10.0,
    options: IntegratorOptions | None = None, chunk: int = 64,
) -> P2DSolution:
    """Constant voltage ``V`` [V] until ``|I_app| <= i_cut`` [A/m^2] or ``t_max`` [s]."""
    _common_checks(t_max, dt_out)
    _check_voltage(cell, "V", V)
    if i_cut is not None:
        check_positive("i_cut", i_cut, "A.m-2")
    options = options or DEFAULT_OPTIONS
    x, z = _start(cell, soc0, x0, z0)
    rec = _Recorder(cell)
    dae = cell.dae_cv
    i_guess = 0.0
    zc = cell.z_for_cv(z, i_guess)
    try:
        zc = dae.consistent_algebraic(x, np.array([V]), zc)
    except ConsistencyError as err:
        y = np.asarray(cell.dae.output_function(x, z, 0.0)).ravel()
        rec.add(np.array([0.0]), y[None, :], x[None, :], z[None, :])
        return rec.solution(f"domain: no consistent state at V = {V} V ({err})", "cv")
    y = np.asarray(dae.output_function(x, zc, V)).ravel()
    rec.add(np.array([0.0]), y[None, :], x[None, :], zc[None, :])
    events = ([_i_cut_event(i_cut)] if i_cut is not None else []) + _domain_events()
    x, zc, t, reason = _run_segment(cell, dae, V, x, zc, 0.0, t_max, dt_out, events,
                                    options, rec, chunk)
    reason = reason or REASON_T_MAX
    rec.events.append((t, reason))
    return rec.solution(reason, "cv")


def simulate_cccv(
    cell: P2DCell, I_app: float, v_max: float = 4.2, soc0: float | None = None, *,
    x0: Any = None, z0: Any = None, i_cut: float = 1.0, t_max: float = 7200.0,
    dt_out: float = 10.0, options: IntegratorOptions | None = None, chunk: int = 64,
) -> P2DSolution:
    """CC-CV charge: ``I_app`` [A/m^2] > 0 until ``v_max`` [V], then CV at ``v_max`` until
    the current falls to ``i_cut`` [A/m^2], or ``t_max`` [s] in total."""
    _common_checks(t_max, dt_out)
    check_positive("I_app (CC-CV charges)", I_app, "A.m-2")
    check_positive("i_cut", i_cut, "A.m-2")
    if i_cut >= I_app:
        raise ValueError(f"i_cut ({i_cut} A.m-2) must be below the CC current ({I_app})")
    _check_voltage(cell, "v_max", v_max)
    options = options or DEFAULT_OPTIONS
    x, z = _start(cell, soc0, x0, z0)
    rec = _Recorder(cell)
    z = _record_initial(cell, cell.dae, x, z, I_app, rec)
    events = _voltage_events(v_max, None) + _domain_events()
    x, z, t, reason = _run_segment(cell, cell.dae, I_app, x, z, 0.0, t_max, dt_out, events,
                                   options, rec, chunk)
    if reason != REASON_V_MAX:
        reason = reason or REASON_T_MAX
        rec.events.append((t, reason))
        return rec.solution(reason, "cccv")
    rec.events.append((t, REASON_V_MAX))
    i_now = float(rec.y[-1][cell.dae.output_index("I_app")])
    zc = cell.z_for_cv(z, i_now)
    ev_cv = [_i_cut_event(i_cut), *_domain_events()]
    if t_max - t > 1e-9:
        x, zc, t, reason = _run_segment(cell, cell.dae_cv, v_max, x, zc, t, t_max - t,
                                        dt_out, ev_cv, options, rec, chunk)
    else:
        reason = None
    reason = reason or REASON_T_MAX
    rec.events.append((t, reason))
    return rec.solution(reason, "cccv")


__all__ = [
    "DEFAULT_OPTIONS",
    "P2DSolution",
    "simulate_cc",
    "simulate_cccv",
    "simulate_cv",
    "simulate_profile",
]
