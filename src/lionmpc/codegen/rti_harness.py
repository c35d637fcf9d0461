"""A C test and timing harness of the RTI controller of :func:`lionmpc.codegen.rti.export_rti`.

``<name>_rti_main.c`` reads, from the file ``argv[1]`` (stdin without it or for ``-``),
the controller state
(``LIONMPC_<NAME>_STATE_SIZE`` values), ``x0`` (nx), ``u_prev`` (nu), ``v_set`` (nv p,
column-major), ``y_bias`` (nb) and ``backoff`` (nb), whitespace separated; then repeats
``argv[2]`` times (default 1) from that state: ``init``, ``feedback``, ``prepare``, each
call timed with ``clock_gettime(CLOCK_MONOTONIC)``. It prints::

    status <feedback status> <prepare status> <QP phase>
    <u_1> ... <u_nu>           (one per line, %.17g)
    feedback_us <median> <max>
    prepare_us <median> <max>

:func:`compile_rti_harness` builds it with gcc, :func:`run_rti_harness` runs it.
"""

from __future__ import annotations

import shutil
import subprocess
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from lionmpc.codegen.export import ExportError
from lionmpc.codegen.rti import RTIExport


def _source(exp: RTIExport) -> str:
    n, up, sz = exp.name, f"LIONMPC_{exp.name.upper()}", exp.sizes
    sizes = {"state": exp.state_size, "x0": sz.nx, "u_prev": sz.nu, "v_set": sz.nv * sz.p,
             "y_bias": sz.nb, "backoff": sz.nb}
    decl = "\n".join(f"static double {k}[{max(v, 1)}];" for k, v in sizes.items())
    reads = "\n".join(f"  if (read_values(fp, {k}, {v})) return 2;" for k, v in sizes.items())
    return f"""/* {n}_rti_main.c: test and timing harness of the lionmpc RTI controller
 * (generated; see lionmpc.codegen.rti_harness). */
#define _POSIX_C_SOURCE 199309L
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>
#include "{n}_rti.h"

{decl}
static double u[{max(sz.nu, 1)}];

static double now_us(void) {{
  struct timespec ts;
  clock_gettime(CLOCK_MONOTONIC, &ts);
  return 1e6 * (double)ts.tv_sec + 1e-3 * (double)ts.tv_nsec;
}}

static int read_values(FILE* fp, double* v, int n) {{
  int i;
  for (i = 0; i < n; ++i) {{
    if (fscanf(fp, "%lf", &v[i]) != 1) {{
      fprintf(stderr, "input ended after %d of %d values of an array\\n", i, n);
      return 1;
    }}
  }}
  return 0;
}}

static int cmp(const void* a, const void* b) {{
  double x = *(const double*)a, y = *(const double*)b;
  return (x > y) - (x < y);
}}

static void stats(const char* what, double* t, int n) {{
  qsort(t, (size_t)n, sizeof(double), cmp);
  printf("%s %.3f %.3f\\n", what, n % 2 ? t[n / 2] : 0.5 * (t[n / 2 - 1] + t[n / 2]),
         t[n - 1]);
}}

int main(int argc, char* argv[]) {{
  FILE* fp = argc > 1 && strcmp(argv[1], "-") != 0 ? fopen(argv[1], "r") : stdin;
  int r, i, repeats = argc > 2 ? atoi(argv[2]) : 1, sf = -9, sp = -9;
  double *t_fb, *t_pr, t0, t1, t2;
  if (!fp) {{ fprintf(stderr, "cannot open %s\\n", argv[1]); return 2; }}
  if (repeats < 1) {{ fprintf(stderr, "repeats must be >= 1\\n"); return 2; }}
{reads}
  t_fb = (double*)malloc(sizeof(double) * (size_t)repeats);
  t_pr = (double*)malloc(sizeof(double) * (size_t)repeats);
  if (!t_fb || !t_pr) return 3;
  for (r = 0; r < repeats; ++r) {{
    if (lionmpc_{n}_init(state) != 0) {{ fprintf(stderr, "init failed\\n"); return 3; }}
    t0 = now_us();
    sf = lionmpc_{n}_feedback(x0, u_prev, v_set, y_bias, backoff, u);
    t1 = now_us();
    sp = sf == 0 ? lionmpc_{n}_prepare() : -3;
    t2 = now_us();
    t_fb[r] = t1 - t0;
    t_pr[r] = t2 - t1;
  }}
  printf("status %d %d %d\\n", sf, sp, lionmpc_{n}_phase());
  for (i = 0; i < {up}_NU; ++i) printf("%.17g\\n", u[i]);
  stats("feedback_us", t_fb, repeats);
  stats("prepare_us", t_pr, repeats);
  free(t_fb);
  free(t_pr);
  lionmpc_{n}_free();
  return 0;
}}
"""


def compile_rti_harness(exp: RTIExport, library: str | Path | None = None,
                        compiler: str = "gcc", flags: Sequence[str] = ("-O2",),
                        timeout: float = 900.0) -> Path:
    """Write ``<name>_rti_main.c`` and build ``folder/<name>_rti_harness``: linked to the
    compiled controller ``library`` (:func:`~lionmpc.codegen.rti.build_library`; found at
    run time by its folder, ``rpath``) when given, else compiled with the sources."""
    path = shutil.which(compiler)
    if path is None:
        raise ExportError(f"C compiler {compiler!r} not found")
    main = exp.export.folder / f"{exp.name}_rti_main.c"
    main.write_text(_source(exp))
    exe = exp.export.folder / f"{exp.name}_rti_harness"
    if library is not None:
        lib = Path(library).resolve()
        code = [str(lib), f"-Wl,-rpath,{lib.parent}"]
    else:
        code = list(map(str, exp.sources))
    cmd = [path, *flags, "-o", str(exe), str(main), *code, "-lm"]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, check=False)
    if proc.returncode != 0:
        raise ExportError(f"{' '.join(cmd)} failed: {proc.stderr.strip()[-2000:]}")
    return exe


@dataclass(frozen=True)
class HarnessRun:
    """One run of the harness: statuses of the last repetition, its input ``u``, and the
    median and max over the repetitions of the feedback and preparation times [us]."""

    status_feedback: int
    status_prepare: int
    phase: int
    u: np.ndarray
    feedback_us: tuple[float, float]
    prepare_us: tuple[float, float]


def run_rti_harness(exe: str | Path, state: np.ndarray, x0: np.ndarray, u_prev: np.ndarray,
                    v_set: np.ndarray, y_bias: np.ndarray, backoff: np.ndarray,
                    repeats: int = 1, timeout: float = 600.0) -> HarnessRun:
    """Run the harness on one sample's data (``v_set`` (nv, p)), ``repeats`` times."""
    if not (isinstance(repeats, int) and repeats >= 1):
        raise ValueError(f"repeats must be an integer >= 1, got {repeats!r}")
    vals = [np.ravel(np.asarray(a, dtype=float), order="F")
            for a in (state, x0, u_prev, v_set, y_bias, backoff)]
    text = "\n".join(f"{v:.17g}" for a in vals for v in a)
    proc = subprocess.run([str(exe), "-", str(repeats)], input=text, capture_output=True,
                          text=True, timeout=timeout, check=False)
    if proc.returncode != 0:
        raise ExportError(f"RTI harness failed ({proc.returncode}): {proc.stderr.strip()}")
    lines = proc.stdout.splitlines()
    head = lines[0].split()
    if head[0] != "status" or len(lines) < 3:
        raise ExportError(f"unexpected harness output: {proc.stdout[:200]!r}")
    fb = lines[-2].split()
    pr = lines[-1].split()
    return HarnessRun(int(head[1]), int(head[2]), int(head[3]),
                      np.array([float(v) for v in lines[1:-2]]),
                      (float(fb[1]), float(fb[2])), (float(pr[1]), float(pr[2])))
