"""Compilation of the SQP's Functions (``NMPCConfig.jit``) through the disk cache."""

from __future__ import annotations

import dataclasses
from typing import Any

from lionmpc.control.sqp.functions import SQPFunctions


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
