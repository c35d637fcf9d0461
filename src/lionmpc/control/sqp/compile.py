"""Compilation of the SQP's Functions (``NMPCConfig.jit``) through the disk cache,
with the simplified-Newton hybrids where the model allows them."""

from __future__ import annotations

import dataclasses
from typing import Any

from lionmpc.control.problem import ResolvedProblem
from lionmpc.control.sqp.functions import (
    RTI_FUNCTIONS,
    SOLVE_FUNCTIONS,
    SQPFunctions,
    build_functions,
)
from lionmpc.control.sqp.simplified import SIMPLIFIED_FLAGS, SimplifiedNewton
from lionmpc.models.dae import DAEModel


def compile_functions(model: DAEModel, problem: ResolvedProblem, fns: SQPFunctions,
                      newton: str, newton_correction: bool, simplified: bool,
                      ) -> tuple[SQPFunctions, list[str], bool]:
    """``(fns compiled, messages, hybrids taken)``: the SQP's Functions for ``jit``
    (``SOLVE_FUNCTIONS``, with ``rti`` also ``RTI_FUNCTIONS``); ``linearize`` and
    ``simulate`` (with ``rti`` also ``evaluate``) the simplified-Newton hybrids (gcc
    :data:`SIMPLIFIED_FLAGS`) when ``simplified`` and the model has an
    ``operating_point``, algebraic states and one collocation element per interval, and
    they build and compile; otherwise the exact ones (uncompiled, the hybrids would be
    slower than those: without a compiler the exact Functions stay)."""
    cfg = problem.config
    names = SOLVE_FUNCTIONS + (RTI_FUNCTIONS if cfg.rti else ())
    notes: list[str] = []
    taken = False
    if (simplified and model.operating_point is not None and cfg.collocation_elements == 1
            and model.nz > 0):
        try:
            hyb = build_functions(model, problem, newton, newton_correction=newton_correction,
                                  simplified=SimplifiedNewton(model.operating_point))
        except (ValueError, RuntimeError) as err:  # e.g. a structurally zero pivot
            notes.append(f"simplified Newton: not built ({str(err)[:200]}), the exact "
                         "Newton Functions are used")
        else:
            from lionmpc.codegen.cache import FunctionCache

            # with rti also the preparation's evaluation of the new plan
            hyb_names = ("linearize", "simulate") + (("evaluate",) if cfg.rti else ())
            fast, msgs = compiled(hyb, hyb_names, FunctionCache(flags=SIMPLIFIED_FLAGS))
            notes += msgs
            if any(getattr(fast, n) is getattr(hyb, n) for n in hyb_names):
                notes.append("simplified Newton: not compiled, the exact Newton Functions "
                             "are used")
            else:
                fns = dataclasses.replace(fns, **{n: getattr(fast, n) for n in hyb_names})
                names = tuple(n for n in names if n not in hyb_names)
                taken = True
    fns, msgs = compiled(fns, names)
    return fns, [*notes, *msgs], taken


def compiled(fns: SQPFunctions, names: tuple[str, ...], cache: Any = None,
             ) -> tuple[SQPFunctions, list[str]]:
    """``fns`` with the Functions ``names`` compiled by a
    :class:`lionmpc.codegen.FunctionCache` (``cache``; None: the default cache folder),
    no derivatives generated (the SQP evaluates them numerically only), and the cache's
    messages (no compiler: the Functions stay uncompiled, said there).

    A compiled Function is a ``casadi.external``: it cannot be code-generated again."""
    from lionmpc.codegen.cache import CompileError, FunctionCache

    fc = cache if cache is not None else FunctionCache()
    out, notes = {}, []
    for nm in names:
        try:
            out[nm] = fc.compile(getattr(fns, nm), ())
        except CompileError as err:  # recorded, the Function runs uncompiled
            notes.append(f"{nm}: compilation failed ({str(err)[:200]}): runs uncompiled")
    return dataclasses.replace(fns, **out), [*fc.messages, *notes]
