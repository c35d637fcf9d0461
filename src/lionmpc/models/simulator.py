"""Step a :class:`~lionmpc.models.dae.DAEModel` forward in time with CasADi integrators.

The :class:`Simulator` is the *plant* of a closed loop (and the "one simulation
call" of the paper's Table III): it holds the input constant over one sampling
interval ``dt`` and integrates the DAE with IDAS, after re-solving the algebraic
states for the new input (consistent initialization at every input jump).
"""

from __future__ import annotations

import math
import numbers
from dataclasses import dataclass, field
from typing import Any

import casadi as ca
import numpy as np

from lionmpc.models.dae import ConsistencyError, DAEModel

#: Allowed integrator tolerances (in the model's scaled variables): below 1e-14 is
#: under double-precision round-off, above 0.1 is no accuracy at all.
TOLERANCE_RANGE = (1e-14, 0.1)
#: Allowed IDAS step limit per call: the cap on the work of one integrator call.
MAX_NUM_STEPS_RANGE = (1, 10_000_000)
#: Allowed sampling interval of a :class:`Simulator` [s] and its dense output points.
DT_RANGE = (1e-6, 1e7)
SUBSTEPS_RANGE = (1, 10_000)


def check_sampling(dt: Any, substeps: Any) -> None:
    """A plant's sampling interval ``dt`` [s] (in :data:`DT_RANGE`) and its dense output
    points per interval ``substeps`` (an integer in :data:`SUBSTEPS_RANGE`);
    ``ValueError`` naming the argument and the range."""
    if isinstance(dt, bool) or not isinstance(dt, numbers.Real) or not (
            math.isfinite(dt) and DT_RANGE[0] <= dt <= DT_RANGE[1]):
        raise ValueError(f"dt must be in [{DT_RANGE[0]:g}, {DT_RANGE[1]:g}] s, got {dt!r}")
    if isinstance(substeps, bool) or not isinstance(substeps, numbers.Integral) or not (
            SUBSTEPS_RANGE[0] <= substeps <= SUBSTEPS_RANGE[1]):
        raise ValueError(f"substeps must be an integer in [{SUBSTEPS_RANGE[0]}, "
                         f"{SUBSTEPS_RANGE[1]}], got {substeps!r}")


class SimulationError(RuntimeError):
    """The DAE integrator failed (e.g. the state left the model's domain)."""


def check_compiler_options(owner: str, compiler: Any, cache_dir: Any) -> None:
    """The compiler and disk-cache options of a compiled path (``IntegratorOptions``,
    ``RadauSettings``): a non-empty compiler name, a cache folder path or None; a
    ``ValueError`` naming ``owner.field`` otherwise."""
    if not isinstance(compiler, str) or not compiler:
        raise ValueError(f"{owner}.compiler must be a non-empty string, got {compiler!r}")
    if cache_dir is not None and not isinstance(cache_dir, str):
        raise ValueError(f"{owner}.cache_dir must be a path string or None, "
                         f"got {cache_dir!r}")


@dataclass(frozen=True)
class IntegratorOptions:
    """Options of the DAE integrator.

    Attributes:
        method: a CasADi integrator plugin that handles DAEs: ``"idas"`` (variable
            order BDF, adaptive; the default and the accuracy reference) or
            ``"collocation"`` (fixed-step Radau IIA collocation).
        abstol: absolute tolerance (in the model's own, scaled variables), in
            [1e-14, 0.1].
        reltol: relative tolerance, in [1e-14, 0.1].
        max_num_steps: IDAS step limit per call, in [1, 1e7] (bounds the work of one
            call: a call that needs more fails instead of running on).
        finite_elements: number of fixed steps per interval for ``"collocation"``
            (1..1000).
        degree: collocation degree (stages) for ``"collocation"`` (1..9).
        jit: compile the integrator's residual and Jacobian functions to machine code
            with ``compiler`` (CasADi JIT), kept in the disk cache of
            :mod:`lionmpc.codegen` (``cache_dir``), and the consistent initialization
            too: same results to round-off; P2D protocols about 2x faster, a 30 s
            plant step 2-6x (docs/codegen.md). The first build of an integrator
            compiles (~6 s for the P2D model), later builds in any process load it
            (~0.1-0.3 s).
            Without a working compiler the integrator runs uncompiled (the reason is
            logged to ``lionmpc.codegen``).
        compiler: the C compiler of ``jit`` (a name on ``PATH`` or a path).
        cache_dir: the cache folder of ``jit`` (None: ``$LIONMPC_CACHE_DIR``, else
            ``~/.cache/lionmpc``).
        extra: further CasADi integrator options, passed through unchanged.
    """

    method: str = "idas"
    abstol: float = 1e-8
    reltol: float = 1e-8
    max_num_steps: int = 20000
    finite_elements: int = 4
    degree: int = 3
    jit: bool = False
    compiler: str = "gcc"
    cache_dir: str | None = None
    extra: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.method not in ("idas", "collocation"):
            raise ValueError(
                f"IntegratorOptions.method must be 'idas' or 'collocation', got {self.method!r}"
            )
        for name in ("abstol", "reltol"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, numbers.Real) or not (
                    TOLERANCE_RANGE[0] <= v <= TOLERANCE_RANGE[1]):
                raise ValueError(f"IntegratorOptions.{name} must be in [{TOLERANCE_RANGE[0]:g}, "
                                 f"{TOLERANCE_RANGE[1]:g}], got {v!r}")
        for name, (lo, hi) in (("max_num_steps", MAX_NUM_STEPS_RANGE),
                               ("finite_elements", (1, 1000)), ("degree", (1, 9))):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, numbers.Integral) or not lo <= v <= hi:
                raise ValueError(f"IntegratorOptions.{name} must be an integer in "
                                 f"[{lo}, {hi}], got {v!r}")
        if not isinstance(self.jit, bool):
            raise ValueError(f"IntegratorOptions.jit must be True or False, got {self.jit!r}")
        check_compiler_options("IntegratorOptions", self.compiler, self.cache_dir)
        if not isinstance(self.extra, dict):
            raise ValueError(f"IntegratorOptions.extra must be a dict, got {self.extra!r}")

    def casadi_options(self) -> dict[str, Any]:
        """The option dict for ``casadi.integrator`` (without the JIT options:
        :func:`build_integrator` adds them through the cache)."""
        if self.method == "idas":
            opts: dict[str, Any] = {
                "abstol": self.abstol,
                "reltol": self.reltol,
                "max_num_steps": self.max_num_steps,
                "calc_ic": True,
            }
        else:
            opts = {
                "number_of_finite_elements": self.finite_elements,
                "interpolation_order": self.degree,
                "collocation_scheme": "radau",
                "rootfinder": "newton",
                "rootfinder_options": {"abstol": 1e-10, "max_iter": 50, "error_on_fail": False},
            }
        opts.update(self.extra)
        return opts


def build_integrator(name: str, dae: dict[str, Any], tf: float | np.ndarray,
                     options: IntegratorOptions, plugin: str | None = None) -> ca.Function:
    """``casadi.integrator(name, plugin or options.method, dae, 0, tf, ...)``; with
    ``options.jit`` compiled through the disk cache (:mod:`lionmpc.codegen.integrators`)."""
    plugin = plugin or options.method
    if options.jit:
        from lionmpc.codegen.integrators import cached_integrator

        return cached_integrator(name, plugin, dae, 0.0, tf, options.casadi_options(),
                                 options.compiler, options.cache_dir)
    return ca.integrator(name, plugin, dae, 0.0, tf, options.casadi_options())


def make_integrator(
    model: DAEModel, grid: float | np.ndarray, options: IntegratorOptions | None = None,
    name: str = "F",
) -> ca.Function:
    """A CasADi integrator of ``model`` from t = 0 over ``grid`` [s].

    ``grid`` is either the interval length ``dt`` (outputs at ``dt`` only) or an
    increasing array of output times > 0 (outputs at each).
    Inputs ``x0, z0, p=u``; outputs ``xf, zf`` (one column per output time).
    """
    options = options or IntegratorOptions()
    tout = np.atleast_1d(np.asarray(grid, dtype=float))
    if (tout.size == 0 or not np.all(np.isfinite(tout)) or np.any(tout <= 0)
            or np.any(np.diff(tout) <= 0)):
        raise ValueError("grid must be dt > 0 or an increasing array of times > 0 [s]")
    tf = float(tout[0]) if tout.size == 1 else tout
    return build_integrator(name, model.integrator_dae(), tf, options)


def consistent_z(init: Any, model: DAEModel, x: Any, u: Any, z_guess: Any) -> np.ndarray:
    """``z`` consistent with ``(x, u)``: the compiled plain Newton ``init`` (``(z_guess,
    x, u) -> (z, |g|_inf)``, :func:`lionmpc.codegen.integrators.compiled_initializer`)
    when there is one and it converged (|g|_inf <= 1e-8, the tolerance of
    ``consistent_algebraic``), else :meth:`DAEModel.consistent_algebraic` (with its
    line-search fallback; raises ``ConsistencyError``)."""
    if init is not None:
        zc, res = init(np.ravel(z_guess), np.ravel(x), np.ravel(u))
        zc, res = np.asarray(zc).ravel(), float(res)
        if math.isfinite(res) and res <= 1e-8 and np.all(np.isfinite(zc)):
            return zc
    return model.consistent_algebraic(x, u, z_guess)


class Simulator:
    """Plant simulator: one call advances the DAE by ``dt`` with a constant input.

    Args:
        model: the plant model.
        dt: sampling interval [s], in [1e-6, 1e7].
        options: integrator options (IDAS by default).
        substeps: number of evenly spaced output points per interval returned by
            :meth:`step_dense` (used to check constraints between samples), 1..10000.
        role: names the integrator ``f"{model.name}_{role}"`` (its compiled functions'
            cache entries under ``jit``), e.g. ``"plant"`` or ``"check"``.
    """

    def __init__(
        self, model: DAEModel, dt: float, options: IntegratorOptions | None = None,
        substeps: int = 1, role: str = "plant",
    ) -> None:
        if not isinstance(model, DAEModel):
            raise TypeError(f"model must be a DAEModel, got {type(model).__name__}")
        check_sampling(dt, substeps)
        if options is not None and not isinstance(options, IntegratorOptions):
            raise TypeError(f"options must be IntegratorOptions, got {type(options).__name__}")
        self.model = model
        self.dt = float(dt)
        self.substeps = int(substeps)
        self.options = options or IntegratorOptions()
        self.t_sub = self.dt * np.arange(1, self.substeps + 1) / self.substeps
        grid = self.t_sub if self.substeps > 1 else self.dt
        self._F = make_integrator(model, grid, self.options, name=f"{model.name}_{role}")
        self._init = None
        if self.options.jit:  # compiled consistent initialization (None: no compiler)
            from lionmpc.codegen.integrators import compiled_initializer

            self._init = compiled_initializer(model, self.options.compiler,
                                              self.options.cache_dir)

    def _consistent(self, x: Any, u: np.ndarray, z: Any) -> np.ndarray:
        """``z`` consistent with ``(x, u)`` (:func:`consistent_z`)."""
        return consistent_z(self._init, self.model, x, u, z)

    def step(self, x: Any, z: Any, u: Any) -> tuple[np.ndarray, np.ndarray]:
        """Advance one interval from ``(x, z)`` under input ``u``.

        The algebraic states are first made consistent with the new input.
        Returns ``(x_next, z_next)``; raises :class:`SimulationError` if the
        integrator fails or returns non-finite values.
        """
        X, Z, _ = self.step_dense(x, z, u)
        return X[-1], Z[-1]

    def step_dense(self, x: Any, z: Any, u: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Like :meth:`step`, but returns ``(X, Z, z_start)``: states at the
        ``substeps`` output times ``t_sub`` [s after the interval start], shapes
        (substeps, nx) and (substeps, nz), and the algebraic state made consistent
        with ``u`` at the interval start.
        """
        u = np.ravel(np.asarray(u, dtype=float))
        try:
            z = self._consistent(x, u, z)
        except ConsistencyError as err:
            raise SimulationError(str(err)) from err
        try:
            res = self._F(x0=np.ravel(x), z0=z, p=u)
        except RuntimeError as err:
            raise SimulationError(f"{self.model.name}: integrator failed: {err}") from err
        X = np.asarray(res["xf"]).reshape(self.model.nx, -1, order="F").T
        Z = np.asarray(res["zf"]).reshape(self.model.nz, -1, order="F").T
        if not (np.all(np.isfinite(X)) and np.all(np.isfinite(Z))):
            raise SimulationError(f"{self.model.name}: integrator returned non-finite values")
        return X, Z, z

    def simulate(
        self, x0: Any, z0: Any, u_sequence: Any
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Open-loop simulation over ``len(u_sequence)`` intervals.

        Returns ``(t, X, Z)`` with ``t`` [s] of shape (N+1,), ``X`` (N+1, nx), ``Z`` (N+1, nz);
        row k of Z is the algebraic state at the end of interval k (row 0: initial).
        """
        return open_loop(self, x0, z0, u_sequence)


def open_loop(sim: Any, x0: Any, z0: Any, u_sequence: Any
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The open-loop simulation of any stepper with ``model``, ``dt`` [s] and
    ``step(x, z, u) -> (x, z)`` (:meth:`Simulator.simulate`,
    ``lionmpc.codegen.CompiledSimulator.simulate``): ``(t, X, Z)``, ``t`` [s] (N+1,),
    ``X`` (N+1, nx), ``Z`` (N+1, nz); row k of Z is the algebraic state at the end of
    interval k (row 0: initial, made consistent with the first input)."""
    U = np.atleast_2d(np.asarray(u_sequence, dtype=float))
    if U.shape[1] != sim.model.nu and U.shape[0] == sim.model.nu:
        U = U.T
    x = np.ravel(np.asarray(x0, dtype=float))
    z = sim.model.consistent_algebraic(x, U[0], z0)
    X, Z = [x], [z]
    for u in U:
        x, z = sim.step(x, z, u)
        X.append(x)
        Z.append(z)
    return sim.dt * np.arange(len(X)), np.array(X), np.array(Z)
