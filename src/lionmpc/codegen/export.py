"""C-code export of CasADi functions for an embedded target (e.g. a BMS micro-controller).

:func:`export_c` writes, into one folder, for functions ``f1, f2, ...`` (plain SX/MX
functions, code-generable solvers such as ``fast_newton`` rootfinders or
``nlpsol("sqpmethod", qpsol="qrqp")``):

* ``<name>_casadi.c`` / ``.h``: CasADi's generated code (``CodeGenerator``);
* ``<name>.h`` / ``<name>.c``: the documented API, one set per function ``f``::

      int lionmpc_f_init(void);      /* once at start-up: 0 on success */
      int lionmpc_f(const double* const in[], double* const out[]);  /* the step */
      void lionmpc_f_free(void);

  ``in[i]`` points to the ``LIONMPC_F_IN_NNZ_i`` values of input ``i`` (e.g. the state,
  column-major), ``out[j]`` to room for ``LIONMPC_F_OUT_NNZ_j`` values (e.g. the next
  state or the input to apply). The return value is the status: 0 on success, nonzero
  if the CasADi function reports a failure (or ``init`` was not called). The step uses
  only static work memory sized at export time (``LIONMPC_F_SZ_W`` doubles,
  ``LIONMPC_F_SZ_IW`` integers); nothing is allocated (no ``malloc``) in the step.
* ``main.c`` (with ``harness=True``): a test program for the first function that reads
  all inputs' values (whitespace separated, in order) from stdin or the file named as
  its argument, calls init and the step once, and prints ``status <s>`` and then every
  output value (``%.17g``, one per line).

:func:`compile_harness` builds it with gcc; :func:`run_harness` calls it from Python
(subprocess); :func:`object_size` reports the code (``text``) and data (``data`` +
``bss``) bytes of the compiled functions (``size`` of the object file).
"""

from __future__ import annotations

import re
import shutil
import subprocess
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import casadi as ca
import numpy as np

_IDENT = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")
_NO_CODEGEN = re.compile(r"#error Code generation not supported for (\w+)")


class ExportError(RuntimeError):
    """The export, its compilation or the harness failed."""


@dataclass(frozen=True)
class ExportResult:
    """What :func:`export_c` wrote.

    Attributes:
        folder: the output folder.
        name: base name of the files.
        sources: the C files to compile (generated code and API wrapper).
        header: the API header.
        harness: ``main.c`` (None if not written).
        functions: the exported function names, in order.
        work: per function ``{"sz_arg", "sz_res", "sz_iw", "sz_w"}`` (static work sizes:
            pointers, pointers, integers, doubles).
    """

    folder: Path
    name: str
    sources: tuple[Path, ...]
    header: Path
    harness: Path | None
    functions: tuple[str, ...]
    work: dict[str, dict[str, int]] = field(default_factory=dict)


def _check(functions: Sequence[ca.Function], name: str) -> None:
    if not functions:
        raise ValueError("functions must hold at least one casadi.Function")
    for f in functions:
        if not isinstance(f, ca.Function):
            raise TypeError(f"functions must be casadi.Function objects, got "
                            f"{type(f).__name__}")
        if not _IDENT.match(f.name()):
            raise ValueError(f"function name {f.name()!r} is not a C identifier")
    if not _IDENT.match(name):
        raise ValueError(f"name must be a C identifier, got {name!r}")
    names = [f.name() for f in functions]
    if len(set(names)) != len(names):
        raise ValueError(f"function names must be distinct, got {names}")


def _wrapper(functions: Sequence[ca.Function], name: str) -> tuple[str, str]:
    guard = f"LIONMPC_{name.upper()}_H"
    h = [f"/* {name}.h: lionmpc C export (generated; see docs/codegen.md).",
         " * Each function f: call lionmpc_f_init() once, then lionmpc_f(in, out) per step;",
         " * in[i] holds LIONMPC_F_IN_NNZ_i doubles, out[j] room for LIONMPC_F_OUT_NNZ_j.",
         " * Return value: 0 = success, nonzero = failure (status). Static work memory,",
         " * no allocation in the step. Not reentrant (one static work area per function). */",
         f"#ifndef {guard}", f"#define {guard}", "#ifdef __cplusplus", 'extern "C" {',
         "#endif", ""]
    c = [f"/* {name}.c: lionmpc C export, API wrapper (generated). */", f'#include "{name}.h"',
         f'#include "{name}_casadi.h"', ""]
    for f in functions:
        fn, up = f.name(), f"LIONMPC_{f.name().upper()}"
        h.append(f"/* {fn}: inputs " + ", ".join(
            f"{f.name_in(i)}[{f.nnz_in(i)}]" for i in range(f.n_in())) + "; outputs " + ", ".join(
            f"{f.name_out(j)}[{f.nnz_out(j)}]" for j in range(f.n_out())) + " */")
        h += [f"#define {up}_N_IN {f.n_in()}", f"#define {up}_N_OUT {f.n_out()}"]
        h += [f"#define {up}_IN_NNZ_{i} {f.nnz_in(i)}  /* {f.name_in(i)} */"
              for i in range(f.n_in())]
        h += [f"#define {up}_OUT_NNZ_{j} {f.nnz_out(j)}  /* {f.name_out(j)} */"
              for j in range(f.n_out())]
        h += [f"#define {up}_SZ_W {f.sz_w()}", f"#define {up}_SZ_IW {f.sz_iw()}",
              f"int lionmpc_{fn}_init(void);",
              f"int lionmpc_{fn}(const double* const in[], double* const out[]);",
              f"void lionmpc_{fn}_free(void);", ""]
        c += [f"static const casadi_real* {fn}_arg[{max(f.sz_arg(), 1)}];",
              f"static casadi_real* {fn}_res[{max(f.sz_res(), 1)}];",
              f"static casadi_int {fn}_iw[{max(f.sz_iw(), 1)}];",
              f"static casadi_real {fn}_w[{max(f.sz_w(), 1)}];",
              f"static int {fn}_mem = -1;", "",
              f"int lionmpc_{fn}_init(void) {{",
              f"  if ({fn}_mem >= 0) return 0;",
              f"  {fn}_incref();",
              f"  {fn}_mem = {fn}_checkout();",
              f"  return {fn}_mem >= 0 ? 0 : 1;", "}", "",
              f"int lionmpc_{fn}(const double* const in[], double* const out[]) {{",
              "  int i;",
              f"  if ({fn}_mem < 0) return -1;",
              f"  for (i = 0; i < {f.n_in()}; ++i) {fn}_arg[i] = in[i];",
              f"  for (i = 0; i < {f.n_out()}; ++i) {fn}_res[i] = out[i];",
              f"  return {fn}({fn}_arg, {fn}_res, {fn}_iw, {fn}_w, {fn}_mem);", "}", "",
              f"void lionmpc_{fn}_free(void) {{",
              f"  if ({fn}_mem >= 0) {{ {fn}_release({fn}_mem); {fn}_decref(); }}",
              f"  {fn}_mem = -1;", "}", ""]
    h += ["#ifdef __cplusplus", "}", "#endif", f"#endif /* {guard} */", ""]
    return "\n".join(h), "\n".join(c)


def _harness(f: ca.Function, name: str) -> str:
    fn = f.name()
    n_in = sum(f.nnz_in(i) for i in range(f.n_in()))
    n_out = sum(f.nnz_out(j) for j in range(f.n_out()))
    ins = ", ".join(f"in_buf + {sum(f.nnz_in(k) for k in range(i))}" for i in range(f.n_in()))
    outs = ", ".join(f"out_buf + {sum(f.nnz_out(k) for k in range(j))}"
                     for j in range(f.n_out()))
    return f"""/* main.c: test harness of {fn} (generated by lionmpc). Reads {n_in} input values
 * (inputs in order, whitespace separated) from stdin or the file argv[1]; prints
 * "status <s>" and the {n_out} output values, one per line. */
#include <stdio.h>
#include "{name}.h"

static double in_buf[{max(n_in, 1)}];
static double out_buf[{max(n_out, 1)}];

int main(int argc, char* argv[]) {{
  FILE* fp = argc > 1 ? fopen(argv[1], "r") : stdin;
  const double* in[{max(f.n_in(), 1)}] = {{{ins}}};
  double* out[{max(f.n_out(), 1)}] = {{{outs}}};
  int i, status;
  if (!fp) {{ fprintf(stderr, "cannot open %s\\n", argv[1]); return 2; }}
  for (i = 0; i < {n_in}; ++i) {{
    if (fscanf(fp, "%lf", &in_buf[i]) != 1) {{
      fprintf(stderr, "expected {n_in} input values, read %d\\n", i);
      return 2;
    }}
  }}
  if (lionmpc_{fn}_init() != 0) {{ fprintf(stderr, "init failed\\n"); return 3; }}
  status = lionmpc_{fn}(in, out);
  printf("status %d\\n", status);
  for (i = 0; i < {n_out}; ++i) printf("%.17g\\n", out_buf[i]);
  lionmpc_{fn}_free();
  return 0;
}}
"""


def export_c(functions: Sequence[ca.Function], folder: str | Path, name: str = "lionmpc_step",
             harness: bool = True) -> ExportResult:
    """Write ``functions`` as C sources + the API header (+ ``main.c``) into ``folder``."""
    functions = list(functions)
    _check(functions, name)
    out = Path(folder)
    out.mkdir(parents=True, exist_ok=True)
    cg = ca.CodeGenerator(f"{name}_casadi.c", {"with_header": True})
    for f in functions:
        cg.add(f)
    cg.generate(str(out) + "/")
    gen = out / f"{name}_casadi.c"
    missing = sorted(set(_NO_CODEGEN.findall(gen.read_text())))
    if missing:
        gen.unlink()
        raise ExportError(f"cannot be code generated: {', '.join(missing)} (e.g. IDAS "
                          "integrators; use a code-generable stepper, "
                          "lionmpc.codegen.radau_step)")
    hdr, src = _wrapper(functions, name)
    (out / f"{name}.h").write_text(hdr)
    (out / f"{name}.c").write_text(src)
    main = None
    if harness:
        main = out / "main.c"
        main.write_text(_harness(functions[0], name))
    work = {f.name(): {"sz_arg": int(f.sz_arg()), "sz_res": int(f.sz_res()),
                       "sz_iw": int(f.sz_iw()), "sz_w": int(f.sz_w())} for f in functions}
    return ExportResult(out, name, (out / f"{name}_casadi.c", out / f"{name}.c"),
                        out / f"{name}.h", main, tuple(f.name() for f in functions), work)


def _compiler(compiler: str) -> str:
    path = shutil.which(compiler)
    if path is None:
        raise ExportError(f"C compiler {compiler!r} not found")
    return path


def compile_harness(result: ExportResult, compiler: str = "gcc",
                    flags: Sequence[str] = ("-O2",), timeout: float = 600.0) -> Path:
    """Build ``main.c`` with the exported sources into ``folder/harness``."""
    if result.harness is None:
        raise ExportError("the export has no harness (export_c(harness=True))")
    exe = result.folder / "harness"
    cmd = [_compiler(compiler), *flags, "-o", str(exe), str(result.harness),
           *map(str, result.sources), "-lm"]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, check=False)
    if proc.returncode != 0:
        raise ExportError(f"{' '.join(cmd)} failed: {proc.stderr.strip()[-2000:]}")
    return exe


def run_harness(exe: str | Path, inputs: Sequence[np.ndarray], timeout: float = 60.0
                ) -> tuple[int, np.ndarray]:
    """Run the harness on ``inputs`` (one array per function input, nonzeros in
    column-major order): ``(status, all output values)``."""
    text = "\n".join(f"{v:.17g}" for a in inputs for v in np.ravel(a, order="F"))
    proc = subprocess.run([str(exe)], input=text, capture_output=True, text=True,
                          timeout=timeout, check=False)
    if proc.returncode != 0:
        raise ExportError(f"harness failed ({proc.returncode}): {proc.stderr.strip()}")
    lines = proc.stdout.split()
    if len(lines) < 2 or lines[0] != "status":
        raise ExportError(f"unexpected harness output: {proc.stdout[:200]!r}")
    return int(lines[1]), np.array([float(v) for v in lines[2:]])


def object_size(result: ExportResult, compiler: str = "gcc", flags: Sequence[str] = ("-O2",),
                sources: Sequence[Path] | None = None) -> dict[str, int]:
    """Bytes of code (``text``), initialized data (``data``) and zeroed static memory
    (``bss``, the work arrays) of the exported functions (``sources``, default the
    export's) compiled to object files (the harness excluded), summed; ``ExportError``
    without ``size`` (binutils)."""
    size = shutil.which("size")
    if size is None:
        raise ExportError("the 'size' tool (binutils) is needed to measure code size")
    total = {"text": 0, "data": 0, "bss": 0}
    for src in (result.sources if sources is None else sources):
        obj = Path(src).with_suffix(".o")
        proc = subprocess.run([_compiler(compiler), *flags, "-c", str(src), "-o", str(obj)],
                              capture_output=True, text=True, check=False)
        if proc.returncode != 0:
            raise ExportError(f"compiling {src.name} failed: {proc.stderr.strip()[-2000:]}")
        rows = subprocess.run([size, str(obj)], capture_output=True, text=True,
                              check=True).stdout.splitlines()
        text, data, bss = (int(v) for v in rows[1].split()[:3])
        total["text"] += text
        total["data"] += data
        total["bss"] += bss
    return total
