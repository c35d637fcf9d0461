"""Semi-explicit index-1 DAE models built on CasADi symbols.

Every model in lionmpc (thin film, P2D) is a :class:`DAEModel`::

    dx/dt = f(x, z, u)        (differential states x)
        0 = g(x, z, u)        (algebraic states z, dg/dz non-singular)
        y = h(x, z, u)        (named outputs: controlled and constrained quantities)

Parameters are numeric and baked into the expressions when a model is built, so
the controller's model and the plant are simply two instances built from two
parameter objects (model-plant mismatch). The model is autonomous: time enters
only through the piecewise-constant inputs ``u``.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from functools import cached_property
from typing import Any

import casadi as ca
import numpy as np

from lionmpc.numerics.buffered import PerThread


class ModelError(ValueError):
    """A model was built or used with inconsistent data."""


class ConsistencyError(RuntimeError):
    """Consistent initialization (solving g(x, z, u) = 0 for z) failed."""


def _column(sym: ca.SX, what: str) -> ca.SX:
    if not isinstance(sym, ca.SX | ca.MX):
        raise ModelError(f"{what} must be a CasADi SX/MX expression, got {type(sym).__name__}")
    if sym.numel() == 0:
        return ca.SX(0, 1) if isinstance(sym, ca.SX) else ca.MX(0, 1)
    if sym.size2() != 1:
        raise ModelError(f"{what} must be a column vector, got shape {sym.shape}")
    return sym


@dataclass(frozen=True, eq=False)
class DAEModel:
    """A semi-explicit index-1 DAE with named inputs, states and outputs.

    Attributes:
        x: differential states (column SX symbol).
        z: algebraic states (column SX symbol, may be empty).
        u: inputs, piecewise constant between sample instants (column SX symbol).
        ode: right-hand side ``f(x, z, u)``, same size as ``x``.
        alg: algebraic residual ``g(x, z, u)``, same size as ``z``.
        outputs: named scalar outputs ``h(x, z, u)`` (e.g. ``"V"``, ``"SOC"``,
            ``"eta_plating"``); these are the names NMPC configurations refer to.
        output_labels: display name with units per output, PyBaMM style
            (``{"V": "Cell voltage [V]"}``); outputs without a label use their key.
        x_names, z_names, u_names: optional names of the individual entries.
        name: model name.
        parameters: the parameter object the model was built from (kept for reference).
        operating_point: ``(x, z, u)``, a representative state and input of the model
            (numbers; ``z`` need not be consistent with ``u``), or None. Used where a
            numeric point is needed when a solver is built, before any state is known:
            the static pivot orders of the compiled simplified-Newton SQP intervals
            (:mod:`lionmpc.control.sqp.simplified`). P2D cells set their rested state
            at 50 % SOC with a 1C charge current (as ``codegen.plant.p2d_pivot_point``).
    """

    x: ca.SX
    z: ca.SX
    u: ca.SX
    ode: ca.SX
    alg: ca.SX
    outputs: Mapping[str, ca.SX]
    output_labels: Mapping[str, str] = field(default_factory=dict)
    x_names: Sequence[str] = ()
    z_names: Sequence[str] = ()
    u_names: Sequence[str] = ()
    name: str = "dae"
    parameters: Any = None
    operating_point: tuple[Any, Any, Any] | None = None

    def __post_init__(self) -> None:
        x = _column(self.x, "x")
        z = _column(self.z, "z")
        u = _column(self.u, "u")
        ode = _column(self.ode, "ode")
        alg = _column(self.alg, "alg")
        for attr, val in (("x", x), ("z", z), ("u", u), ("ode", ode), ("alg", alg)):
            object.__setattr__(self, attr, val)
        if ode.numel() != x.numel():
            raise ModelError(f"ode has {ode.numel()} entries but x has {x.numel()}")
        if alg.numel() != z.numel():
            raise ModelError(f"alg has {alg.numel()} entries but z has {z.numel()}")
        if u.numel() < 1:
            raise ModelError("a model needs at least one input u")
        for key, expr in self.outputs.items():
            if not isinstance(expr, ca.SX | ca.MX) or expr.numel() != 1:
                raise ModelError(f"output {key!r} must be a scalar CasADi expression")
        for attr, n in (("x_names", x.numel()), ("z_names", z.numel()), ("u_names", u.numel())):
            names = getattr(self, attr)
            if names and len(names) != n:
                raise ModelError(f"{attr} has {len(names)} names for {n} entries")
        if self.operating_point is not None:
            op = self.operating_point
            sizes = (x.numel(), z.numel(), u.numel())
            if not isinstance(op, tuple | list) or len(op) != 3:
                raise ModelError("operating_point must be a tuple (x, z, u)")
            vals = tuple(np.ravel(np.asarray(v, dtype=float)) for v in op)
            for nm, v, n in zip(("x", "z", "u"), vals, sizes, strict=True):
                if v.size != n or not np.all(np.isfinite(v)):
                    raise ModelError(f"operating_point {nm} must be {n} finite numbers, "
                                     f"got {v.size}")
            object.__setattr__(self, "operating_point", vals)
        # Building the functions checks that no free symbols remain.
        try:
            _ = self.dae_function
            _ = self.output_function
        except RuntimeError as err:  # CasADi raises RuntimeError on free variables
            raise ModelError(
                f"model {self.name!r}: expressions depend on unknown symbols: {err}"
            ) from err

    # ----- sizes and names -------------------------------------------------------------
    @cached_property
    def nx(self) -> int:
        """Number of differential states."""
        return int(self.x.numel())

    @cached_property
    def nz(self) -> int:
        """Number of algebraic states."""
        return int(self.z.numel())

    @cached_property
    def nu(self) -> int:
        """Number of inputs."""
        return int(self.u.numel())

    @property
    def output_names(self) -> tuple[str, ...]:
        """Output names in the order of :attr:`output_function`."""
        return tuple(self.outputs)

    def label(self, output: str) -> str:
        """Display name with units of an output."""
        self.output_index(output)
        return self.output_labels.get(output, output)

    def output_index(self, output: str) -> int:
        """Index of a named output; raises ``KeyError`` listing the known names."""
        try:
            return self.output_names.index(output)
        except ValueError:
            raise KeyError(
                f"unknown output {output!r} of model {self.name!r}; "
                f"known outputs: {', '.join(self.output_names)}"
            ) from None

    # ----- CasADi functions (built once) ------------------------------------------------
    @cached_property
    def dae_function(self) -> ca.Function:
        """``(x, z, u) -> (ode, alg)``."""
        return ca.Function(
            f"{self.name}_dae", [self.x, self.z, self.u], [self.ode, self.alg],
            ["x", "z", "u"], ["ode", "alg"],
        )

    @cached_property
    def output_function(self) -> ca.Function:
        """``(x, z, u) -> y`` with ``y`` the outputs stacked in :attr:`output_names` order."""
        y = ca.vertcat(*self.outputs.values()) if self.outputs else ca.SX(0, 1)
        return ca.Function(
            f"{self.name}_outputs", [self.x, self.z, self.u], [y], ["x", "z", "u"], ["y"]
        )

    def _newton(self, line_search: bool) -> ca.Function:
        g = ca.Function("g", [self.z, ca.vertcat(self.x, self.u)], [self.alg])
        return ca.rootfinder(
            f"{self.name}_init{'_ls' if line_search else ''}", "newton", g,
            {"abstol": 1e-12, "max_iter": 100 if line_search else 20,
             "error_on_fail": False, "line_search": line_search},
        )

    @cached_property
    def _rootfinder(self) -> ca.Function:
        """Newton with a line search: robust from poor guesses (e.g. a rest state)."""
        return self._newton(line_search=True)

    @cached_property
    def _rootfinder_fast(self) -> ca.Function:
        """Plain Newton: a few iterations from a good guess (the usual case)."""
        return self._newton(line_search=False)

    def _buffered(self, name: str) -> PerThread:
        """The Function ``getattr(self, name)`` evaluated into NumPy buffers (one per
        thread), built on first use: the numerical helpers call these small Functions
        per sample, where an ordinary call's NumPy-to-DM conversions cost more than the
        Functions themselves (P2D outputs: 70 us against 3.7 us)."""
        cache = self.__dict__.setdefault("_buffers", {})  # frozen: not via setattr
        f = cache.get(name)
        if f is None:
            f = cache[name] = PerThread(getattr(self, name))
        return f

    def integrator_dae(self) -> dict[str, ca.SX]:
        """The DAE as the dict ``casadi.integrator`` takes (inputs enter as ``p``)."""
        return {"x": self.x, "z": self.z, "p": self.u, "ode": self.ode, "alg": self.alg}

    # ----- numerical helpers -------------------------------------------------------------
    def evaluate_outputs(self, x: Any, z: Any, u: Any) -> dict[str, float]:
        """All outputs at one point, as a name -> float dict."""
        return dict(zip(self.output_names, self.outputs_at(x, z, u).tolist(), strict=True))

    def outputs_at(self, x: Any, z: Any, u: Any) -> np.ndarray:
        """All outputs at one point, shape ``(ny,)`` in :attr:`output_names` order (the
        values of :attr:`output_function`, evaluated into a NumPy buffer)."""
        return self._buffered("output_function")(x, z, u)[0].ravel()

    def residual(self, x: Any, z: Any, u: Any) -> np.ndarray:
        """Algebraic residual ``g(x, z, u)`` as a NumPy vector."""
        return self._buffered("dae_function")(x, z, u)[1].ravel()

    def consistent_algebraic(
        self, x: Any, u: Any, z_guess: Any, tol: float = 1e-8
    ) -> np.ndarray:
        """Solve ``g(x, z, u) = 0`` for ``z`` by Newton's method from ``z_guess``
        (plain Newton first; Newton with a line search if that fails).

        This is the consistent initialization done at t = 0 and again whenever the
        input jumps at a sample instant. Raises :class:`ConsistencyError` if the
        residual (infinity norm, in the model's own scaling) stays above ``tol``.
        """
        if self.nz == 0:
            return np.zeros(0)
        xu = np.concatenate([np.ravel(x), np.ravel(u)])
        # buffered: a failure inside the rootfinder shows in the residual checked here
        z = self._buffered("_rootfinder_fast")(z_guess, xu)[0].ravel()
        res = np.max(np.abs(self.residual(x, z, u)))
        if not np.isfinite(res) or res > tol:  # plain Newton failed: line search
            z = self._buffered("_rootfinder")(z_guess, xu)[0].ravel()
            res = np.max(np.abs(self.residual(x, z, u)))
        if not np.isfinite(res) or res > tol:
            raise ConsistencyError(
                f"model {self.name!r}: consistent initialization failed "
                f"(|g|_inf = {res:.3g} > {tol:g}); try a better z_guess"
            )
        return z
