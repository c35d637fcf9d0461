"""Compiled plant simulation with the simplified-Newton Radau IIA step, falling back to IDAS.

:class:`RadauStepper` wraps the compiled step of :mod:`lionmpc.codegen.stepper` (one
Jacobian and one real + one complex static-pivot sparse LU per step, ``iterations``
simplified Newton iterations, all in one C function called through NumPy buffers) with
RADAU5's strategy around it: a step whose Newton residual is above
``RadauSettings.newton_tol`` but contracting is continued once with a new Jacobian at
its iterate; a step whose residual stays too large, or whose embedded error estimate
exceeds 1, is retried shorter; accepted steps set the next length (RADAU5's
controller) and the next Newton guess (their collocation polynomial, extrapolated).

:class:`CompiledSimulator` has the interface of :class:`~lionmpc.models.simulator.
Simulator` (``step``, ``step_dense``, ``simulate``, ``dt``, ``t_sub``, ``model``): each
interval is covered by such adaptive steps (the length carried over between intervals;
after an input change, detected as ``z`` inconsistent with the new ``u``, the first step
tries the length the first step after the previous change took).
When the step length falls below :data:`H_MIN` (or states are not finite) the interval
is done by IDAS (the accurate default :class:`IntegratorOptions`) and the reason is
recorded in :attr:`CompiledSimulator.fallbacks` and logged (``lionmpc.codegen``).
Opt-in: the default plant stays IDAS. Accuracy and timings: docs/codegen.md.
"""

from __future__ import annotations

import contextlib
import logging
import math
import numbers
from dataclasses import dataclass, field
from typing import Any

import casadi as ca
import numpy as np

from lionmpc.codegen.cache import CompileError
from lionmpc.codegen.integrators import compiled_initializer, function_cache
from lionmpc.codegen.nan_safe import finite_norm_inf
from lionmpc.codegen.stepper import ITERATIONS_RANGE, radau_iia_tableau, simplified_radau_step
from lionmpc.models.dae import ConsistencyError, DAEModel
from lionmpc.models.simulator import (
    IntegratorOptions,
    SimulationError,
    Simulator,
    check_compiler_options,
    check_sampling,
    consistent_z,
    open_loop,
)

LOG = logging.getLogger("lionmpc.codegen")
#: Step-size control (RADAU5's): safety factor, largest shrink and growth per step.
SAFETY, SHRINK_MAX, GROW_MAX = 0.9, 0.2, 4.0
#: A step proposed to end within this factor of the interval end is stretched to it
#: (the error estimate still checks it): one step instead of a step and a sliver.
STRETCH = 1.25
#: Shortest step [s] before a step counts as failed (IDAS fallback).
H_MIN = 1e-6
_NODES = np.append(0.0, radau_iia_tableau()["c"])


def _basis_coefficients() -> np.ndarray:
    """``C (3, 3)`` with ``B(s) = [s, s^2, s^3] @ C``: the Lagrange basis through
    ``(0, 0), (c_i, e_i)`` (the polynomial vanishes at 0, so it has no constant term)."""
    V = np.vander(_NODES[1:], 4, increasing=True)[:, 1:]
    return np.linalg.inv(V)


_BASIS = _basis_coefficients()


def dense_basis(s: np.ndarray) -> np.ndarray:
    """``B (len(s), 3)``: the stage increments' collocation polynomial at the fractions
    ``s`` of the step is ``B @ Z`` (Lagrange through ``(0, 0), (c_i, Z_i)``)."""
    s = np.atleast_1d(np.asarray(s, dtype=float))[:, None]
    return np.hstack([s, s * s, s * s * s]) @ _BASIS


@dataclass
class Step:
    """An accepted step: from ``w0 = (x0, z0)`` at ``t0`` [s] over ``h`` [s], stage
    increments ``Z (3, n)``; :meth:`at` interpolates (order 3 collocation polynomial)."""

    t0: float
    h: float
    w0: np.ndarray
    Z: np.ndarray

    @property
    def end(self) -> np.ndarray:
        """The state at ``t0 + h`` (the last stage: Radau IIA is stiffly accurate)."""
        return self.w0 + self.Z[2]

    def at(self, t: np.ndarray) -> np.ndarray:
        """States ``w (len(t), n)`` at the times ``t`` [s] in ``[t0, t0 + h]``."""
        return self.w0[None, :] + dense_basis((np.asarray(t) - self.t0) / self.h) @ self.Z


class _Buffered:
    """Zero-copy evaluation of a CasADi function through NumPy buffers (saves the DM
    conversions, tens of microseconds per call of the P2D step)."""

    def __init__(self, f: ca.Function) -> None:
        self.f = f  # keep the function alive as long as its buffer
        self._buf, self._eval = f.buffer()
        self.inputs = [np.zeros(f.size1_in(i) * f.size2_in(i)) for i in range(f.n_in())]
        self.outputs = [np.zeros(f.size1_out(i) * f.size2_out(i)) for i in range(f.n_out())]
        for i, a in enumerate(self.inputs):
            self._buf.set_arg(i, memoryview(a))
        for i, a in enumerate(self.outputs):
            self._buf.set_res(i, memoryview(a))

    def __call__(self, *args: Any) -> list[np.ndarray]:
        """Evaluate at ``args`` (given in order; fewer: the rest keep their values);
        the outputs are the buffers themselves (copy what is kept)."""
        for a, v in zip(self.inputs, args, strict=False):
            a[:] = v
        self._eval()
        return self.outputs


@dataclass(frozen=True)
class RadauSettings:
    """Settings of the compiled simplified-Newton Radau IIA step.

    Attributes:
        iterations: simplified Newton iterations per element (a fixed count), in [1, 30].
        abstol, reltol: tolerances of the embedded error estimate (scaled model
            variables), in [1e-14, 0.1].
        newton_tol: largest accepted Newton residual (state units: x rows times the
            element length, z rows as ``g``), in [1e-14, 0.1].
        compiler: the C compiler (name on ``PATH`` or a path); without a working one
            the step runs in CasADi's virtual machine (same results, about 14x slower).
        cache_dir: folder of the compiled library (None: ``$LIONMPC_CACHE_DIR``, else
            ``~/.cache/lionmpc``).
    """

    iterations: int = 6
    abstol: float = 1e-5
    reltol: float = 1e-5
    newton_tol: float = 1e-4
    compiler: str = "gcc"
    cache_dir: str | None = None

    def __post_init__(self) -> None:
        lo, hi = ITERATIONS_RANGE
        if isinstance(self.iterations, bool) or not isinstance(self.iterations, int) or not (
                lo <= self.iterations <= hi):
            raise ValueError(f"RadauSettings.iterations must be an integer in [{lo}, {hi}], "
                             f"got {self.iterations!r}")
        for name in ("abstol", "reltol", "newton_tol"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, numbers.Real) or not (
                    1e-14 <= v <= 0.1):
                raise ValueError(f"RadauSettings.{name} must be in [1e-14, 0.1], got {v!r}")
        check_compiler_options("RadauSettings", self.compiler, self.cache_dir)


@dataclass
class StepperStats:
    """Work counters of a compiled stepper: ``calls`` of the compiled step, ``rejected``
    element attempts (residual or error too large), ``fallbacks`` to IDAS."""

    calls: int = 0
    rejected: int = 0
    fallbacks: int = 0
    reasons: list[str] = field(default_factory=list)


class RadauStepper:
    """The compiled step ``(x0, z0, u, h, Z_guess) -> (xf, zf, residual, error,
    contraction, Z)`` of ``model`` (see :func:`~lionmpc.codegen.stepper.
    simplified_radau_step`), compiled through the disk cache (uncompiled, with the
    reason in :attr:`messages`, without a compiler).

    ``pivot_point``: ``(x, z, u)`` where the static pivot order is chosen (a state in
    the middle of the operating range; it must not depend on the run, or every run
    compiles again).
    """

    def __init__(self, model: DAEModel, pivot_point: tuple, settings: RadauSettings | None
                 = None, _function: ca.Function | None = None) -> None:
        if not isinstance(model, DAEModel):
            raise TypeError(f"model must be a DAEModel, got {type(model).__name__}")
        settings = settings or RadauSettings()
        if not isinstance(settings, RadauSettings):
            raise TypeError(f"settings must be RadauSettings, got {type(settings).__name__}")
        self.model = model
        self.settings = settings
        self.pivot_point = pivot_point
        self.n = model.nx + model.nz
        cache = function_cache(settings.cache_dir, settings.compiler)
        self.compiled = cache.available
        self.messages = list(cache.messages)
        if _function is None:
            f = simplified_radau_step(model, pivot_point, settings.iterations)
            try:
                _function = cache.compile(f, ())
            except CompileError as err:  # noted, runs in CasADi's virtual machine
                self.compiled = False
                self.messages.append(f"compiled Radau step runs uncompiled: {err}")
                LOG.warning("%s", self.messages[-1])
                _function = f
        self.f = _function
        self.stats = StepperStats()
        self._rejected: tuple[float, float, float] | None = None  # (t, h, error)
        self._fb = _Buffered(self.f)
        self._in = self._fb.inputs
        self._in[6][0], self._in[7][0] = settings.abstol, settings.reltol

    def __call__(self, x: np.ndarray, z: np.ndarray, u: np.ndarray, h: float,
                 Z_guess: np.ndarray | None = None, w_jac: np.ndarray | None = None
                 ) -> tuple[np.ndarray, np.ndarray, float, float, float, np.ndarray]:
        """One element of length ``h`` [s]: ``(xf, zf, residual, error, contraction,
        Z (3, n))`` as NumPy values (``Z_guess`` None: zeros; ``w_jac`` None:
        ``(x, z)``)."""
        self.stats.calls += 1
        a = self._in
        a[0][:], a[1][:], a[2][:], a[3][0] = x, z, u, h
        if Z_guess is None:
            a[4][:] = 0.0
        else:
            a[4][:] = np.ravel(Z_guess)
        if w_jac is None:
            a[5][:self.model.nx], a[5][self.model.nx:] = x, z
        else:
            a[5][:] = w_jac
        o = self._fb()
        return (o[0].copy(), o[1].copy(), float(o[2][0]), float(o[3][0]), float(o[4][0]),
                o[5].reshape(3, self.n).copy())

    def retuned(self, settings: RadauSettings) -> RadauStepper:
        """A stepper with other run-time settings (tolerances) sharing this one's
        compiled function (``iterations``, ``compiler`` and ``cache_dir`` must match)."""
        old = self.settings
        if (settings.iterations, settings.compiler, settings.cache_dir) != (
                old.iterations, old.compiler, old.cache_dir):
            raise ValueError("retuned: iterations, compiler and cache_dir must be those of "
                             "the compiled function")
        twin = RadauStepper(self.model, self.pivot_point, settings, _function=self.f)
        twin.compiled, twin.messages = self.compiled, list(self.messages)
        return twin

    def predict(self, last: Step | None, h: float) -> np.ndarray | None:
        """Starting stage increments for a step of ``h`` after ``last``: its collocation
        polynomial extrapolated (RADAU5's starting values); None: zeros."""
        if last is None:
            return None
        r = h / last.h
        B = dense_basis(1.0 + r * _NODES[1:])
        return B @ last.Z - last.Z[2][None, :]

    def attempt(self, x: np.ndarray, z: np.ndarray, u: np.ndarray, h: float,
                guess: np.ndarray | None) -> tuple[np.ndarray, float, float, str]:
        """One step of ``h`` [s] with a Jacobian refresh when Newton is too slow: the
        first call uses ``J(x, z)``; if its residual is above ``newton_tol`` but it
        contracted (ratio < 1), a second call continues from its iterate with the
        Jacobian at its end state. Returns ``(Z (3, n), residual, error, why)`` with
        ``why`` empty when converged."""
        xf, zf, res, err, th, Z = self(x, z, u, h, guess)
        tol = self.settings.newton_tol
        # ``residual`` is infinite when any residual entry or any stage is not finite
        # (``simplified_radau_step``): a finite residual means finite stages
        if math.isfinite(res) and res > tol and th < 1.0:
            xf, zf, res, err, th, Z = self(x, z, u, h, Z, np.concatenate([xf, zf]))
        if not (math.isfinite(res) and res <= tol):
            self.stats.rejected += 1
            return Z, res, err, (f"Newton residual {res:.2e} > {tol:g} (contraction "
                                 f"{th:.2f}) at h = {h:.3g} s")
        return Z, res, err, ""

    def try_step(self, w: np.ndarray, u: np.ndarray, t: float, h: float,
                 last: Step | None) -> tuple[Step | None, float, str]:
        """One adaptive step from ``w`` at ``t`` [s] with length ``h``: ``(step, h_next,
        why)``; ``step`` None (rejected: ``why`` says why, ``h_next`` is shorter) or the
        accepted :class:`Step` with the next step length by RADAU5's controller."""
        nx = self.model.nx
        Z, _, err, why = self.attempt(w[:nx], w[nx:], u, h, self.predict(last, h))
        if why or not math.isfinite(err) or err > 1.0:
            if not why:
                self.stats.rejected += 1
                why = f"error estimate {err:.3g} > 1 at h = {h:.3g} s"
            if not math.isfinite(err) or "Newton" in why:
                shrink = 0.25
            else:
                shrink = max(SHRINK_MAX, SAFETY * err ** -0.25)
                prev = self._rejected
                if prev is not None and prev[0] == t and prev[1] > h and prev[2] > err:
                    # a second rejection of this step: the estimate's observed order in
                    # h (after a current change it is ~1.5, not 4: order reduction)
                    # sets the next length, instead of the nominal exponent
                    p = min(4.0, max(1.0, math.log(prev[2] / err) / math.log(prev[1] / h)))
                    shrink = max(SHRINK_MAX, min(shrink, SAFETY * err ** (-1.0 / p)))
                self._rejected = (t, h, err)
            return None, h * shrink, why
        self._rejected = None
        factor = GROW_MAX if err <= 0 else min(GROW_MAX, max(SHRINK_MAX, SAFETY * err ** -0.25))
        return Step(t, h, w, Z), h * factor, ""

    def advance(self, x: np.ndarray, z: np.ndarray, u: np.ndarray, T: float, h: float,
                last: Step | None = None, t0: float = 0.0, max_steps: int = 10000
                ) -> tuple[list[Step], float]:
        """Adaptive steps from ``(x, z)`` at ``t0`` over ``T`` [s] (first try ``h``).
        Returns ``(steps, h_next)``; ``SimulationError`` with the reason when the step
        falls below :data:`H_MIN` or ``max_steps`` attempts are made."""
        w = np.concatenate([x, z])
        steps: list[Step] = []
        t, t_end = t0, t0 + T
        h_next = h
        for _ in range(max_steps):
            if t >= t_end - 1e-12 * max(1.0, abs(t_end)):
                return steps, h_next
            h = min(h_next, t_end - t)
            if t_end - t <= STRETCH * h:  # reach the end in one step rather than two
                h = t_end - t
            step, h_new, why = self.try_step(w, u, t, h, last)
            if step is None:
                if h_new < H_MIN:
                    raise SimulationError(f"Radau step below {H_MIN:g} s at t = {t:.6g} s "
                                          f"({why})")
                h_next = h_new
                continue
            steps.append(step)
            last = step
            w = step.end
            t += h
            h_next = max(h_new, h_next) if h < h_next else h_new  # a clipped last step
        raise SimulationError(f"{max_steps} Radau step attempts did not reach t = {t_end:g} s")


def p2d_pivot_point(cell: Any) -> tuple[np.ndarray, np.ndarray, list[float]]:
    """The pivot point of a P2D cell's stepper: the rested cell at 50 % SOC under a 1C
    charge (fixed, so that the compiled step is built once per cell)."""
    x, z = cell.initial_state(50.0)
    return x, z, [float(cell.params.one_c_current)]


class CompiledSimulator:
    """Plant simulator on the compiled Radau IIA step (opt-in; module docstring).

    Args:
        model: the plant model.
        dt: sampling interval [s], in [1e-6, 1e7].
        pivot_point: ``(x, z, u)`` for the static pivot order (:class:`RadauStepper`).
        settings: :class:`RadauSettings`.
        fallback: options of the IDAS fallback (default: the accurate
            ``IntegratorOptions()``).
        substeps: dense output points per interval (:meth:`step_dense`), as in
            :class:`Simulator`; between the Radau steps the states come from the
            collocation polynomial (order 3; ``z`` there is not re-solved).
        stepper: an existing :class:`RadauStepper` of ``model`` to use (then
            ``pivot_point`` and ``settings`` are its own).
    """

    def __init__(self, model: DAEModel, dt: float, pivot_point: tuple,
                 settings: RadauSettings | None = None,
                 fallback: IntegratorOptions | None = None, substeps: int = 1,
                 stepper: RadauStepper | None = None) -> None:
        if not isinstance(model, DAEModel):
            raise TypeError(f"model must be a DAEModel, got {type(model).__name__}")
        check_sampling(dt, substeps)
        if fallback is not None and not isinstance(fallback, IntegratorOptions):
            raise TypeError(f"fallback must be IntegratorOptions, got "
                            f"{type(fallback).__name__}")
        self.model = model
        self.dt = float(dt)
        self.substeps = int(substeps)
        self.t_sub = self.dt * np.arange(1, self.substeps + 1) / self.substeps
        if stepper is not None and stepper.model is not model:
            raise ValueError("stepper must be a RadauStepper of the same model")
        self.stepper = stepper or RadauStepper(model, pivot_point, settings)
        self.fallback_options = fallback or IntegratorOptions()
        self._idas: Simulator | None = None
        self._init: Any = None
        self._h = self.dt  # first try of the next step (carried over, RADAU5-like)
        self._h_change = self.dt  # first try after an input change (learnt)
        self._g_norm: Any = None
        #: Reasons of the intervals done by IDAS instead (empty: none).
        self.fallbacks: list[str] = []

    @property
    def stats(self) -> StepperStats:
        """Work counters (compiled calls, rejected steps, IDAS fallbacks)."""
        return self.stepper.stats

    @property
    def options(self) -> RadauSettings:
        """The stepper's numerical settings (:class:`lionmpc.plants.Plant`'s ``options``:
        a closed loop's set-up summary, compared on resume)."""
        return self.stepper.settings

    def _consistent(self, x: np.ndarray, u: np.ndarray, z: Any) -> np.ndarray:
        """``z`` consistent with ``(x, u)`` (compiled Newton, else
        :meth:`DAEModel.consistent_algebraic`), as :class:`Simulator` does."""
        if self._init is None:
            self._init = compiled_initializer(self.model, self.stepper.settings.compiler,
                                              self.stepper.settings.cache_dir) or False
        try:
            return consistent_z(self._init or None, self.model, x, u, z)
        except ConsistencyError as err:
            raise SimulationError(str(err)) from err

    def step_dense(self, x: Any, z: Any, u: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """As :meth:`Simulator.step_dense`: ``(X (substeps, nx), Z (substeps, nz),
        z_start)``, ``z_start`` consistent with ``u`` at the interval start."""
        x = np.ravel(np.asarray(x, dtype=float))
        u = np.ravel(np.asarray(u, dtype=float))
        changed = self._input_changed(x, np.ravel(np.asarray(z, dtype=float)), u)
        z = self._consistent(x, u, z) if changed else np.ravel(np.asarray(z, dtype=float))
        return self._advance(x, z, u, changed)

    def step(self, x: Any, z: Any, u: Any) -> tuple[np.ndarray, np.ndarray]:
        """Advance one interval: ``(x_next, z_next)``. Unlike :meth:`step_dense` (and
        IDAS), ``z`` is not made consistent with ``u`` first: Radau IIA solves the
        algebraic equations at its stages and uses ``z`` only as the Newton guess and
        Jacobian point (about a third of a plant step saved; the IDAS fallback makes
        it consistent itself)."""
        x = np.ravel(np.asarray(x, dtype=float))
        u = np.ravel(np.asarray(u, dtype=float))
        z = np.ravel(np.asarray(z, dtype=float))
        X, Z, _ = self._advance(x, z, u, self._input_changed(x, z, u))
        return X[-1], Z[-1]

    def _input_changed(self, x: np.ndarray, z: np.ndarray, u: np.ndarray) -> bool:
        """``z`` is not consistent with ``(x, u)`` (|g|_inf > 1e-6): the input jumped at
        the interval start (compiled residual norm, from the cache)."""
        if self._g_norm is None:
            m = self.model
            f = ca.Function(f"{m.name}_alg_norm", [m.x, m.z, m.u], [finite_norm_inf(m.alg)])
            settings = self.stepper.settings
            with contextlib.suppress(CompileError):  # uncompiled then: same value
                f = function_cache(settings.cache_dir, settings.compiler).compile(f, ())
            self._g_norm = _Buffered(f)
        return float(self._g_norm(x, z, u)[0][0]) > 1e-6

    def _advance(self, x: np.ndarray, z: np.ndarray, u: np.ndarray, changed: bool
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The interval by adaptive Radau steps. After an input change the first step
        tries the length that the first step after the previous change took (the
        transient of a current change needs ~10 s steps; learnt, not fixed), else the
        length carried over from the last step."""
        nx = self.model.nx
        rejected = self.stats.rejected
        try:
            steps, h_next = self.stepper.advance(x, z, u, self.dt,
                                                 self._h_change if changed else self._h)
            self._h = h_next
            if changed:
                grow = 1.1 if self.stats.rejected == rejected else 1.0
                self._h_change = min(self.dt, grow * steps[0].h)
        except SimulationError as err:
            reason = f"compiled Radau step failed ({err}): IDAS instead"
            self.fallbacks.append(reason)
            self.stats.fallbacks += 1
            self.stats.reasons.append(reason)
            LOG.warning("%s: %s", self.model.name, reason)
            self._h = self.dt
            if self._idas is None:
                self._idas = Simulator(self.model, self.dt, self.fallback_options,
                                       self.substeps)
            return self._idas.step_dense(x, z, u)
        if self.substeps == 1:  # the last step ends at dt (to round-off)
            w = steps[-1].end
            return w[None, :nx], w[None, nx:], z
        ends = np.array([st.t0 + st.h for st in steps])
        W = np.empty((self.substeps, self.stepper.n))
        for k, t in enumerate(self.t_sub):
            i = min(int(np.searchsorted(ends, t - 1e-9 * self.dt)), len(steps) - 1)
            st = steps[i]
            W[k] = st.end if abs(ends[i] - t) <= 1e-9 * self.dt else st.at([t])[0]
        return W[:, :nx], W[:, nx:], z

    def simulate(self, x0: Any, z0: Any, u_sequence: Any
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Open loop over ``len(u_sequence)`` intervals: ``(t, X, Z)`` as
        :meth:`Simulator.simulate`."""
        return open_loop(self, x0, z0, u_sequence)
