"""CasADi functions of the protocols, built once per cell and setting (cached on the cell).

``casadi.Function.buffer`` evaluations into preallocated NumPy arrays: the chunk
integrator (IDAS over several equal steps, time-scaled so that one build serves every
step length) and the mapped output function.
"""

from __future__ import annotations

from typing import Any

import casadi as ca
import numpy as np

from lionmpc.models.dae import DAEModel
from lionmpc.models.p2d.model import P2DCell
from lionmpc.models.simulator import IntegratorOptions, build_integrator, consistent_z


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
        F = _ChunkIntegrator(build_integrator(f"{dae.name}_chunk{k}", dd, tf, options,
                                              plugin="idas"))
        cell._cache[key] = F
    return F


def _outputs_map(cell: P2DCell, dae: DAEModel, k: int) -> _OutputsMap:
    key = ("outputs", dae.name, k)
    f = cell._cache.get(key)
    if f is None:
        f = _OutputsMap(dae.output_function.map(k))
        cell._cache[key] = f
    return f




class _Consistent:
    """Consistent initialization ``(x, u, z_guess) -> z`` of one DAE: with
    ``options.jit`` a compiled plain Newton (:func:`lionmpc.codegen.integrators.
    compiled_initializer`; residual <= 1e-8 accepted), falling back to
    :meth:`DAEModel.consistent_algebraic` (which raises ``ConsistencyError``)."""

    def __init__(self, dae: DAEModel, options: IntegratorOptions) -> None:
        self.dae = dae
        self.f = None
        if options.jit:
            from lionmpc.codegen.integrators import compiled_initializer

            self.f = compiled_initializer(dae, options.compiler, options.cache_dir)

    def __call__(self, x: Any, u: Any, z_guess: Any) -> np.ndarray:
        return consistent_z(self.f, self.dae, x, u, z_guess)


def _consistent(cell: P2DCell, dae: DAEModel, options: IntegratorOptions) -> _Consistent:
    key = ("consistent", dae.name, options.jit, options.compiler, options.cache_dir)
    f = cell._cache.get(key)
    if f is None:
        f = _Consistent(dae, options)
        cell._cache[key] = f
    return f
