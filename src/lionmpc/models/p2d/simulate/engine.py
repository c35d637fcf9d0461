"""Integration of one constant-input segment with located events (the protocols' engine).

A segment is integrated by IDAS on an *event grid*: the output interval ``dt_out``
divided into ``ceil(dt_out / DT_CHECK)`` equal steps, so the events are checked at
least every :data:`DT_CHECK` seconds of simulated time whatever the output grid (only
the output points, every ``dt_out``, and the located stop are recorded). Several event
steps are done per IDAS call (a *chunk*); after each call every event is evaluated at
every step, and the first crossing is located inside its step: one dense IDAS call
with the Illinois method on an interpolation, else the Illinois method on the step
length.

An integrator failure never skips an event. A failed call of several steps is retried
with shorter calls up to the failure point; once past it, calls grow again (a
*transient* failure costs a few calls, not the rest of the segment). A failed single
step is sub-stepped (halving down to 1/4096 of it) with the events checked at the end
of every sub-step, so a cut-off or domain limit before the failure is found and
located; only a failure that persists at the smallest sub-step ends the segment, as a
``"domain: ..."`` stop at the last valid state.

Work is bounded: each IDAS call is limited to ``IntegratorOptions.max_num_steps``
steps, and a run to :attr:`RunContext.max_calls` calls (a ``"work limit"`` stop, the
data kept). An :class:`~lionmpc.runtime.InterruptGuard` is checked before every call.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from lionmpc.models.dae import ConsistencyError, DAEModel
from lionmpc.models.p2d.model import P2DCell
from lionmpc.models.p2d.simulate.events import (
    REASON_INTERRUPTED,
    REASON_WORK,
    Event,
    IllinoisBracket,
    domain_reason,
    first_fired,
)
from lionmpc.models.p2d.simulate.integrators import (
    _consistent,
    _integrator,
    _outputs_map,
)
from lionmpc.models.p2d.simulate.solution import Recorder
from lionmpc.models.simulator import IntegratorOptions
from lionmpc.runtime import InterruptGuard

#: Longest event step [s]: events are checked at least this often, whatever ``dt_out``.
DT_CHECK = 10.0
#: A failed single step is halved at most this many times before the failure counts as
#: persistent (a domain exit): 1/4096 of the step, 2.4 ms at 10 s.
MAX_HALVINGS = 12
_GRAIN = 8  # IDAS call lengths are multiples of this many steps (few integrator builds)
_LOCATE_K = 32  # sub-intervals of the step that holds a crossing


@dataclass
class RunContext:
    """What every segment of one protocol run shares.

    Attributes:
        cell: the cell.
        options: integrator options.
        rec: the recorder (output points and work counters).
        chunk: event steps per IDAS call (at most).
        guard: interrupt guard checked before every IDAS call (None: not checked).
        max_calls: IDAS call budget of the whole run.
    """

    cell: P2DCell
    options: IntegratorOptions
    rec: Recorder
    chunk: int
    guard: InterruptGuard | None
    max_calls: int

    def stop_requested(self) -> str | None:
        """The reason to stop now (interrupt or work limit), else None."""
        if self.guard is not None and self.guard.requested:
            return f"{REASON_INTERRUPTED} {self.guard.requested}"
        if self.rec.calls >= self.max_calls:
            return (f"{REASON_WORK}: {self.max_calls} integrator calls (each at most "
                    f"{self.options.max_num_steps} IDAS steps)")
        return None


def _ydict(names: tuple[str, ...], Y: np.ndarray) -> dict[str, np.ndarray]:
    return {n: Y[i] for i, n in enumerate(names)}


class _Integration:
    """One constant-input segment: integrator calls, event values, location."""

    def __init__(self, ctx: RunContext, dae: DAEModel, u: float, events: list[Event]) -> None:
        self.ctx = ctx
        self.dae = dae
        self.u = float(u)
        self.uu = np.array([self.u])
        self.events = events
        self.names = dae.output_names
        self.tol = np.array([ev[2] for ev in events])
        self.consistent = _consistent(ctx.cell, dae, ctx.options)

    def call(self, k: int, x: np.ndarray, z: np.ndarray, h: float
             ) -> tuple[np.ndarray, np.ndarray]:
        """IDAS from ``(x, z)`` over ``h`` [s] with ``k`` equal output steps:
        ``(X (nx, k), Z (nz, k))``; ``RuntimeError`` on failure or non-finite values."""
        rec = self.ctx.rec
        rec.calls += 1
        try:
            res = _integrator(self.ctx.cell, self.dae, k, self.ctx.options)(
                x0=x, z0=z, p=[self.u, h])
            X = np.asarray(res["xf"]).reshape(-1, k)
            Z = np.asarray(res["zf"]).reshape(-1, k)
            if not (np.all(np.isfinite(X)) and np.all(np.isfinite(Z))):
                raise RuntimeError("non-finite states")
        except RuntimeError:
            rec.failures += 1
            raise
        return X, Z

    def outputs(self, X: np.ndarray, Z: np.ndarray) -> np.ndarray:
        k = X.shape[1]
        return np.asarray(_outputs_map(self.ctx.cell, self.dae, k)(X, Z, self.u)).reshape(-1, k)

    def output(self, x: np.ndarray, z: np.ndarray) -> np.ndarray:
        return self.dae.outputs_at(x, z, self.uu)

    def g(self, Y: np.ndarray) -> np.ndarray:
        """Event values, shape ``(n_events, n_points)``."""
        yd = _ydict(self.names, Y.reshape(len(self.names), -1))
        return np.array([np.asarray(ev[1](yd), dtype=float).ravel() for ev in self.events]
                        ).reshape(len(self.events), -1)

    def reason_at(self, y: np.ndarray, candidates: list[int]) -> str:
        """Stop reason at a located point: any event on or past its crossing (within
        tolerance) counts, a domain event first; else the first of ``candidates``."""
        g = self.g(y)[:, 0]
        fired = [int(i) for i in np.flatnonzero(g >= -self.tol)]
        return self.events[first_fired(self.events, fired or candidates)][0]

    # ----- location of a crossing in (0, h] ---------------------------------------------
    def locate(self, x: np.ndarray, z: np.ndarray, h: float, which: list[int],
               end: tuple[np.ndarray, np.ndarray] | None
               ) -> tuple[np.ndarray, np.ndarray, float]:
        """Earliest crossing of the events ``which`` in ``(0, h]`` from ``(x, z)``
        (they are negative at 0, one is >= 0 at ``h``, whose state is ``end`` if
        known). Returns the state and the time after the start [s]."""
        located = self._locate_dense(x, z, h, which)
        if located is None:
            located = self._locate_iterative(x, z, h, which, end)
        return located

    def _locate_dense(self, x: np.ndarray, z: np.ndarray, dt: float, which: list[int]
                      ) -> tuple[np.ndarray, np.ndarray, float] | None:
        """Locate the crossing with *one* IDAS call.

        The step is re-integrated with ``_LOCATE_K`` dense outputs (IDAS interpolates
        them, so this costs about one call), and the first sub-interval where an event
        function changes sign is found. Inside it the differential state is
        interpolated linearly (smooth on that scale) and the algebraic state re-solved
        exactly (IDAS's interpolated ``z`` is only as consistent as its tolerance,
        coarser than the event's); the crossing is found by the Illinois method on the
        interpolation fraction, to the event tolerance. ``None`` if the call fails or
        the search does not converge.
        """
        ev = [self.events[i] for i in which]
        try:
            X, Z = self.call(_LOCATE_K, x, z, dt)
        except RuntimeError:
            return None
        G = self.g(self.outputs(X, Z))[which]
        g0 = self.g(self.output(x, z))[which, 0]
        if np.any(g0 >= 0):
            return None
        fired = np.argwhere(G >= 0)
        if not fired.size:
            return None
        col = int(fired[:, 1].min()) + 1  # first sub-point at or past a crossing
        x_a = x if col == 1 else X[:, col - 2]
        z_a = z if col == 1 else Z[:, col - 2]
        x_b, z_b = X[:, col - 1], Z[:, col - 1]
        tol = float(np.min([e[2] for e in ev]))

        def g_at(frac: float, z_guess: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
            xf = x_a + frac * (x_b - x_a)
            zf = self.consistent(xf, self.uu, z_guess)
            return xf, zf, float(np.max(self.g(self.output(xf, zf))[which]))

        try:
            _, _, Ga = g_at(0.0, z_a)
            xe, ze, Gb = g_at(1.0, z_b)
            if not Ga < 0 <= Gb:
                return None
            br = IllinoisBracket(0.0, 1.0, Ga, Gb)
            for _ in range(30):  # Illinois on the interpolation fraction
                frac = br.point()
                xm, zm, Gm = g_at(frac, z_a + frac * (z_b - z_a))
                if Gm >= 0 or abs(Gm) <= tol:
                    xe, ze = xm, zm
                if abs(Gm) <= tol:  # on the crossing to the event tolerance
                    br.hi = frac
                    break
                br.update(frac, Gm)
            else:
                return None
        except ConsistencyError:
            return None
        return xe, ze, dt * (col - 1 + br.hi) / _LOCATE_K

    def _locate_iterative(self, x: np.ndarray, z: np.ndarray, dt: float, which: list[int],
                          end: tuple[np.ndarray, np.ndarray] | None
                          ) -> tuple[np.ndarray, np.ndarray, float]:
        """Illinois method on the step length, ``G(h) = max_i g_i(state after h)``
        (negative at 0, ``>= 0`` at ``dt``); returns a point on the fired side."""
        tol = float(np.min(self.tol[which]))

        def at(h: float) -> tuple[np.ndarray, np.ndarray, float]:
            X, Z = self.call(1, x, z, h)
            return X[:, 0], Z[:, 0], float(np.max(self.g(self.output(X[:, 0], Z[:, 0]))[which]))

        Ga = float(np.max(self.g(self.output(x, z))[which]))
        if end is None:
            try:
                xb, zb, Gb = at(dt)
            except RuntimeError:
                xb = zb = None
                Gb = math.inf
        else:
            xb, zb = end
            Gb = float(np.max(self.g(self.output(xb, zb))[which]))
        best = (xb, zb, dt)
        br = IllinoisBracket(0.0, dt, Ga, Gb)
        for _ in range(40):
            if br.hi - br.lo < 1e-6 * max(dt, 1.0) or (best[0] is not None
                                                       and 0.0 <= br.g_hi <= tol):
                break
            hm = br.point(guard=1e-3)
            try:
                xm, zm, Gm = at(hm)
            except RuntimeError:  # the crossing lies before a failure: treat as fired
                xm = zm = None
                Gm = math.inf
            if xm is not None and Gm >= 0:
                best = (xm, zm, hm)
            br.update(hm, Gm)
        lo = br.lo
        if best[0] is None:  # no valid state on the fired side: the last one before it
            if lo > 0:
                try:
                    xl, zl, _ = at(lo)
                    return xl, zl, lo
                except RuntimeError:
                    pass
            return x, z, 0.0
        return best

    # ----- a failed single step, sub-stepped ----------------------------------------------
    def substep(self, x: np.ndarray, z: np.ndarray, dt: float
                ) -> tuple[np.ndarray, np.ndarray, float, str | None, bool]:
        """Cross one event step of length ``dt`` whose single IDAS call failed.

        Returns ``(x, z, h, reason, record)``: the state after ``h`` [s] (``h = dt``
        and ``reason = None`` if the step was crossed), a stop reason otherwise, and
        whether the returned state is a new point to record.
        """
        pos, h = 0.0, dt / 2.0
        h_min = dt / 2.0**MAX_HALVINGS
        last_err = ""
        while pos < dt * (1.0 - 1e-12):
            stop = self.ctx.stop_requested()
            if stop:
                return x, z, pos, stop, pos > 0
            h = min(h, dt - pos)
            try:
                X, Z = self.call(1, x, z, h)
            except RuntimeError as err:
                last_err = str(err)
                if h <= h_min * (1.0 + 1e-9):  # persistent failure: the domain is left
                    y = self.dae.evaluate_outputs(x, z, self.uu)
                    return x, z, pos, domain_reason(y, last_err, self.ctx.cell.params.c0), \
                        pos > 0
                h /= 2.0
                continue
            xb, zb = X[:, 0], Z[:, 0]
            gb = self.g(self.output(xb, zb))[:, 0]
            fired = [int(i) for i in np.flatnonzero(gb >= 0)]
            if fired:
                xe, ze, he = self.locate(x, z, h, fired, (xb, zb))
                return xe, ze, pos + he, self.reason_at(self.output(xe, ze), fired), True
            x, z, pos = xb, zb, pos + h
            h *= 2.0
        return x, z, dt, None, False


def run_segment(
    ctx: RunContext, dae: DAEModel, u: float, x: np.ndarray, z: np.ndarray, t0: float,
    duration: float, dt_out: float, events: list[Event],
) -> tuple[np.ndarray, np.ndarray, float, str | None]:
    """Integrate one constant-input segment; returns ``(x, z, t, reason or None)``.

    ``z`` is the algebraic state of ``dae``; it is re-initialized for ``u`` first.
    Output points after ``t0`` (every ``dt_out``, and the stop) are appended to
    ``ctx.rec`` as current-controlled states.
    """
    rec = ctx.rec
    run = _Integration(ctx, dae, u, events)
    try:
        z = run.consistent(x, run.uu, z)
    except ConsistencyError as err:
        return x, z, t0, f"domain: no consistent state at the new input ({err})"
    n_out = max(1, math.ceil(duration / dt_out - 1e-9))
    n_sub = max(1, math.ceil(duration / n_out / DT_CHECK - 1e-9))
    n_int = n_out * n_sub
    dt = duration / n_int
    g0 = run.g(run.output(x, z))[:, 0]
    fired0 = [int(i) for i in np.flatnonzero(g0 >= 0)]
    if fired0:
        return x, z, t0, events[first_fired(events, fired0)][0]
    done = 0
    k_next = ctx.chunk
    fail_at = math.inf  # step index where an earlier call failed (reset once passed)

    def record(first: int, X: np.ndarray, Z: np.ndarray, Y: np.ndarray) -> None:
        """Record the output points among steps ``first + 1 .. first + ncols``."""
        idx = first + 1 + np.arange(X.shape[1])
        keep = idx % n_sub == 0
        if np.any(keep):
            rec.add(t0 + dt * idx[keep], Y[:, keep].T, X[:, keep].T, Z[:, keep].T)

    while done < n_int:
        stop = ctx.stop_requested()
        if stop:
            if done % n_sub:  # keep the latest state, also between output points
                y = run.output(x, z)
                rec.add(np.array([t0 + done * dt]), y[None, :], x[None, :], z[None, :])
            return x, z, t0 + done * dt, stop
        if done >= fail_at:
            fail_at = math.inf  # the failure was transient: calls may grow again
        k = _round_calls(max(1, min(k_next, n_int - done, (fail_at - done) // 2)))
        t = t0 + done * dt
        try:
            X, Z = run.call(k, x, z, k * dt)
        except RuntimeError:
            if k > 1:  # retry with shorter calls to keep what is valid; never run into
                # the same failure at once again (a failed IDAS call costs ~10 ms)
                fail_at = min(fail_at, done + k)
                k_next = max(1, k // 4)
                continue
            xs, zs, h, reason, new = run.substep(x, z, dt)
            if reason is not None:
                if new:
                    ys = run.output(xs, zs)
                    rec.add(np.array([t + h]), ys[None, :], xs[None, :], zs[None, :])
                return xs, zs, t + h, reason
            x, z = xs, zs
            record(done, x[:, None], z[:, None], run.output(x, z)[:, None])
            done += 1
            k_next = min(ctx.chunk, _GRAIN)
            continue
        Y = run.outputs(X, Z)
        G = run.g(Y)
        fired = np.argwhere(G >= 0)
        if fired.size:
            col = int(fired[:, 1].min())
            which = [int(i) for i in fired[fired[:, 1] == col][:, 0]]
            if col > 0:
                record(done, X[:, :col], Z[:, :col], Y[:, :col])
                x, z = X[:, col - 1], Z[:, col - 1]
                t += col * dt
            xe, ze, he = run.locate(x, z, dt, which, (X[:, col], Z[:, col]))
            ye = run.output(xe, ze)
            rec.add(np.array([t + he]), ye[None, :], xe[None, :], ze[None, :])
            return xe, ze, t + he, run.reason_at(ye, which)
        record(done, X, Z, Y)
        x, z = X[:, -1], Z[:, -1]
        done += k
        k_next = _next_chunk(G, k, ctx.chunk)
    return x, z, t0 + duration, None


def _round_calls(n: int) -> int:
    """Round a call length down to a multiple of ``_GRAIN`` (or a power of two below it)."""
    if n >= _GRAIN:
        return n - n % _GRAIN
    return 1 << (int(n).bit_length() - 1)


def _next_chunk(G: np.ndarray, k: int, chunk: int) -> int:
    """Size of the next IDAS call: a little past the extrapolated first crossing.

    Integrating far beyond a cut-off wastes time and may leave the model's domain
    (e.g. a discharge continued past its knee), so the call length follows an
    extrapolation of the event functions over the last steps: quadratic through the
    last three points (the voltage is S-shaped in a charge and accelerates into the
    knee of a discharge), linear where that has no root ahead.
    """
    if k < 2:
        return min(chunk, _GRAIN)
    n = min(_steps_to_crossing(g) for g in G) if len(G) else math.inf
    if not math.isfinite(n):
        return chunk
    m = max(4, math.ceil(1.25 * n) + 3)
    return int(min(chunk, _GRAIN * math.ceil(m / _GRAIN)))


def _steps_to_crossing(g: np.ndarray) -> float:
    """Steps until ``g`` (sampled every step, last value < 0) reaches 0."""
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
