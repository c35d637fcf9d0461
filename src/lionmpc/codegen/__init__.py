"""Compiled CasADi functions: a disk cache of compiled functions and integrators
(:mod:`~lionmpc.codegen.cache`, :mod:`~lionmpc.codegen.integrators`), a code-generable
Radau IIA plant step (:mod:`~lionmpc.codegen.radau`), the compiled simplified-Newton
Radau IIA simulation (:mod:`~lionmpc.codegen.stepper`, :mod:`~lionmpc.codegen.plant`:
``CompiledSimulator``; :mod:`~lionmpc.codegen.protocol`: ``compiled_cc``) and C-code
export for embedded targets (:mod:`~lionmpc.codegen.export`). See docs/codegen.md."""

from lionmpc.codegen.cache import (
    CACHE_ENV,
    DERIVATIVES,
    CompileError,
    FunctionCache,
    default_cache_dir,
)
from lionmpc.codegen.plant import CompiledSimulator, RadauSettings, RadauStepper
from lionmpc.codegen.radau import radau_step

__all__ = ["CACHE_ENV", "DERIVATIVES", "CompileError", "CompiledSimulator", "FunctionCache",
           "RadauSettings", "RadauStepper", "default_cache_dir", "radau_step"]
