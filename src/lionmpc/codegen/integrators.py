"""IDAS integrators with JIT-compiled residuals and Jacobians, kept in the disk cache.

CasADi's ``jit`` option compiles the functions an integrator derives from its DAE (the
residual, the Newton-matrix Jacobian, ...) when the integrator is built: about 6 s of
``gcc`` per P2D integrator. :func:`cached_integrator` builds it once with
``jit_serialize="embed"`` and stores the serialized integrator (binaries inside) in the
:class:`~lionmpc.codegen.cache.FunctionCache`; later builds, in any process, load it in
about 0.1 s. The results are those of the uncompiled integrator to round-off (same
IDAS, same tolerances, same expressions).
"""

from __future__ import annotations

import functools
from typing import Any

import casadi as ca
import numpy as np

from lionmpc.codegen.cache import CompileError, FunctionCache, default_cache_dir
from lionmpc.codegen.nan_safe import finite_norm_inf


def function_cache(cache_dir: str | None, compiler: str) -> FunctionCache:
    """One :class:`FunctionCache` per (folder, compiler) and process: the compiler is
    probed once, not at every integrator build (``cache_dir=None``: the default folder
    as ``$LIONMPC_CACHE_DIR`` names it now)."""
    return _function_cache(str(default_cache_dir()) if cache_dir is None else cache_dir,
                           compiler)


@functools.lru_cache(maxsize=8)
def _function_cache(cache_dir: str, compiler: str) -> FunctionCache:
    return FunctionCache(cache_dir, compiler)


def cached_integrator(name: str, plugin: str, dae: dict[str, ca.SX], t0: float,
                      tf: float | np.ndarray, options: dict[str, Any], compiler: str = "gcc",
                      cache_dir: str | None = None) -> ca.Function:
    """``casadi.integrator(name, plugin, dae, t0, tf, options)`` JIT-compiled and cached
    (uncompiled, with the reason in ``function_cache(...).messages``, without a compiler).
    """
    cache = function_cache(cache_dir, compiler)
    keys = [k for k in ("x", "z", "p") if k in dae]
    oracle = ca.Function(f"{name}_oracle", [dae[k] for k in keys],
                         [dae.get("ode", ca.SX(0, 1)), dae.get("alg", ca.SX(0, 1))])
    material = "|".join([oracle.serialize(), plugin, repr(float(t0)),
                         repr(np.atleast_1d(np.asarray(tf, dtype=float)).tolist()),
                         repr(sorted(options.items(), key=lambda kv: kv[0]))])
    return cache.serialized(name, material, lambda jit: ca.integrator(
        name, plugin, dae, t0, tf, {**options, **jit}))


def compiled_initializer(model: Any, compiler: str = "gcc", cache_dir: str | None = None
                         ) -> ca.Function | None:
    """Compiled consistent initialization ``(z_guess, x, u) -> (z, |g(x, z, u)|_inf)``:
    plain Newton (CasADi ``fast_newton``, 1e-12, at most 20 iterations; the caller falls
    back to :meth:`DAEModel.consistent_algebraic` when the residual is too large); None
    without a compiler or algebraic states."""
    cache = function_cache(cache_dir, compiler)
    if not cache.available or model.nz == 0:
        return None
    xu = ca.vertcat(model.x, model.u)
    g = ca.Function("g", [model.z, xu], [model.alg])
    rf = ca.rootfinder(f"{model.name}_init_rf", "fast_newton", g,
                       {"abstol": 1e-12, "max_iter": 20, "error_on_fail": False})
    zg = ca.MX.sym("z", model.nz)
    xs, us = ca.MX.sym("x", model.nx), ca.MX.sym("u", model.nu)
    z = rf(zg, ca.vertcat(xs, us))
    res = finite_norm_inf(g(z, ca.vertcat(xs, us)), z)
    f = ca.Function(f"{model.name}_init", [zg, xs, us], [z, res], ["z_guess", "x", "u"],
                    ["z", "residual"])
    try:
        return cache.compile(f, ())
    except CompileError as err:
        cache.messages.append(f"consistent initialization runs uncompiled: {err}")
        return None
