"""The whole real-time-iteration NMPC step in C, a ctypes driver, and a closed loop of the C
controller against the Python one.

:func:`export_rti` writes the Functions of :mod:`lionmpc.codegen.nmpc` with
:func:`~lionmpc.codegen.export.export_c` and a controller API around them,
``<name>_rti.h`` / ``<name>_rti.c``, that keeps the prepared linearization in static
memory (two buffers, swapped by the preparation; no allocation)::

    int  lionmpc_<name>_init(const double* state);   /* start-up: the prepared state */
    int  lionmpc_<name>_feedback(const double* x0, const double* u_prev,
                                 const double* v_set, const double* y_bias,
                                 const double* backoff, double* u);  /* at the sample */
    int  lionmpc_<name>_prepare(void);               /* after u is applied */
    int  lionmpc_<name>_phase(void);   /* QP of the last feedback: 1 bound-exact,
                                          2 elastic, 3 slack QP, 0 none certified */
    int  lionmpc_<name>_qp_count(void);  /* QPs the last feedback solved */
    double lionmpc_<name>_kkt(void);   /* its KKT error */
    double lionmpc_<name>_residual(void);  /* largest Newton residual of the preparation */
    int  lionmpc_<name>_get_state(double* state);
    void lionmpc_<name>_free(void);

The feedback solves the QPs of :func:`lionmpc.codegen.nmpc.qp_solution` (the bound-exact
QP, the elastic sequence, the slack QP) until one is certified by its KKT error.

Return values: 0 success; ``feedback`` 1 when no QP is certified, ``prepare`` 1 when a
Newton solve failed; -1 init failed, -2 called out of order (``feedback`` needs a
prepared state, ``prepare`` a successful feedback before it). **After a failure (1) the
controller holds no valid state**: ``u`` is untouched, ``feedback``, ``prepare`` and
``get_state`` return -2 until ``init``. The caller applies its own safe input for that
sample (e.g. the next move of the last accepted plan, or a zero current) and
re-initializes from a converged solve (:func:`c_closed_loop` applies the Python
controller's input and re-initializes from its preparation). The state
(``LIONMPC_<NAME>_STATE_SIZE`` doubles) is ``rho0, Jx, Ju, yb0, Yx, Yu, Tx, Tu, t, Us, S,
K`` column-major (:func:`lionmpc.codegen.nmpc.prepared_state`); ``x0`` is the model state
(``nx``), ``v_set`` the setpoints (``nv`` x ``p``, column-major), ``y_bias`` / ``backoff``
one value per bounded output, ``u`` room for ``nu`` values.

:class:`CRTIController` loads the compiled library with ctypes; :func:`c_closed_loop`
drives a plant with it while the Python controller computes its input at every sample.
"""

from __future__ import annotations

import ctypes
import shutil
import subprocess
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from lionmpc.codegen.export import ExportError, ExportResult, export_c
from lionmpc.codegen.nmpc import (
    KKT_TOL,
    NEWTON_TOL,
    PREPARED,
    RTISizes,
    elastic_iterations,
    feedback_functions,
    preparation_function,
    prepared_state,
    sizes,
)


@dataclass(frozen=True)
class RTIExport:
    """What :func:`export_rti` wrote: the underlying :class:`ExportResult`, the controller
    API files, the sizes and the state layout (``offsets[name] = (offset, length)``)."""

    export: ExportResult
    name: str
    header: Path
    source: Path
    sizes: RTISizes
    offsets: dict[str, tuple[int, int]] = field(default_factory=dict)

    @property
    def state_size(self) -> int:
        return sum(n for _, n in self.offsets.values())

    @property
    def sources(self) -> tuple[Path, ...]:
        return (*self.export.sources, self.source)


def _layout(prep: Any) -> dict[str, tuple[int, int]]:
    offsets, o = {}, 0
    for k, src in [(k, k) for k in PREPARED] + [("Us", "Us_next"), ("S", "S_next"),
                                                 ("K", "K_next")]:
        n = prep.nnz_out(src)
        offsets[k] = (o, n)
        o += n
    return offsets


def _api(name: str, fb: str, fbs: str | None, prep: str, sz: RTISizes,
         offsets: dict[str, tuple[int, int]]) -> tuple[str, str]:
    up = f"LIONMPC_{name.upper()}"
    n_state = sum(n for _, n in offsets.values())
    h = [f"/* {name}_rti.h: lionmpc RTI NMPC controller (generated; see docs/codegen.md).",
         " * Per sample: feedback (state in, input out), apply the input, then prepare.",
         " * Return values: 0 success, 1 failure (see lionmpc.codegen.rti), -1 init failed,",
         " * -2 called out of order. After a failure (1) the controller holds no valid",
         " * state: apply a safe input of your own and call init (from a converged",
         " * solve) before the next feedback; until then every call returns -2.",
         " * Static memory only; not reentrant. */",
         f"#ifndef {up}_RTI_H", f"#define {up}_RTI_H", "#ifdef __cplusplus", 'extern "C" {',
         "#endif"]
    for k, v in (("NX", sz.nx), ("NU", sz.nu), ("P", sz.p), ("M", sz.m), ("NK", sz.nk),
                 ("NB", sz.nb), ("NV", sz.nv), ("N_ROWS", sz.n_rows),
                 ("N_SLACK", sz.n_slack), ("STATE_SIZE", n_state)):
        h.append(f"#define {up}_{k} {v}")
    h += [f"#define {up}_OFFSET_{k.upper()} {o}  /* {n} values */"
          for k, (o, n) in offsets.items()]
    h += [f"int lionmpc_{name}_init(const double* state);",
          f"int lionmpc_{name}_feedback(const double* x0, const double* u_prev, "
          "const double* v_set, const double* y_bias, const double* backoff, double* u);",
          f"int lionmpc_{name}_prepare(void);", f"int lionmpc_{name}_phase(void);",
          f"int lionmpc_{name}_qp_count(void);",
          f"double lionmpc_{name}_kkt(void);", f"double lionmpc_{name}_residual(void);",
          f"int lionmpc_{name}_get_state(double* state);", f"void lionmpc_{name}_free(void);",
          "#ifdef __cplusplus", "}", "#endif", f"#endif /* {up}_RTI_H */", ""]
    o_in = [offsets[k][0] for k in (*PREPARED, "Us", "S")]
    o_out = [offsets[k][0] for k in (*PREPARED, "Us", "S", "K")]
    soft_call = (f"  if (!phase) {{  /* last resort: the slack QP by qrqp */\n    ++n_qp;\n"
                 f"    rc = lionmpc_{fbs}(in, out);\n"
                 f"    if (rc == 0 && kkt <= {KKT_TOL!r}) phase = 3;\n  }}" if fbs else "")
    nsl = sz.n_slack
    n_it = elastic_iterations(nsl)
    init_soft = f" || lionmpc_{fbs}_init()" if fbs else ""
    free_soft = f"  lionmpc_{fbs}_free();\n" if fbs else ""
    c = f"""/* {name}_rti.c: lionmpc RTI NMPC controller (generated). */
#include <string.h>
#include "{name}.h"
#include "{name}_rti.h"

static double state_a[{max(n_state, 1)}], state_b[{max(n_state, 1)}];
static double* cur = state_a;
static double* nxt = state_b;
static double it_us[{max(sz.nu * sz.m, 1)}], it_s[{max(sz.nx * sz.p, 1)}];
static double u_buf[{max(sz.nu, 1)}];
static double e_a[{max(nsl, 1)}], e_b[{max(nsl, 1)}];  /* elastic working sets */
static double kkt = 0.0, res = 0.0;
static int phase = 0, n_qp = 0, ready = 0;  /* ready: 0 none, 1 prepared, 2 fed back */
static const int off_in[{len(o_in)}] = {{{", ".join(map(str, o_in))}}};
static const int off_out[{len(o_out)}] = {{{", ".join(map(str, o_out))}}};

int lionmpc_{name}_init(const double* state) {{
  if (lionmpc_{fb}_init(){init_soft} || lionmpc_{prep}_init()) return -1;
  memcpy(cur, state, sizeof(double) * {n_state});
  ready = 1;
  return 0;
}}

int lionmpc_{name}_feedback(const double* x0, const double* u_prev, const double* v_set,
                     const double* y_bias, const double* backoff, double* u) {{
  const double* in[{len(o_in) + 6}];
  double* out[5];
  int i, it, same, rc;
  if (ready != 1) return -2;
  for (i = 0; i < {len(o_in)}; ++i) in[i] = cur + off_in[i];
  in[{len(o_in)}] = x0;
  in[{len(o_in) + 1}] = u_prev;
  in[{len(o_in) + 2}] = v_set;
  in[{len(o_in) + 3}] = y_bias;
  in[{len(o_in) + 4}] = backoff;
  in[{len(o_in) + 5}] = e_a;
  out[0] = u_buf;
  out[1] = it_us;
  out[2] = it_s;
  out[3] = &kkt;
  out[4] = e_b;
  for (i = 0; i < {nsl}; ++i) e_a[i] = 0.0;  /* the bound-exact QP first */
  phase = 0;
  n_qp = 0;
  for (it = 0; it < {n_it}; ++it) {{  /* the elastic sequence */
    ++n_qp;
    rc = lionmpc_{fb}(in, out);
    if (rc == 0 && kkt <= {KKT_TOL!r}) {{
      phase = it ? 2 : 1;
      break;
    }}
    if (rc != 0) {{  /* the QP failed (no outputs): every row elastic */
      for (i = 0; i < {nsl}; ++i) e_b[i] = 1.0;
    }}
    same = 1;
    for (i = 0; i < {nsl}; ++i) {{
      if (e_b[i] != e_a[i]) same = 0;
      e_a[i] = e_b[i];
    }}
    if (same) break;
  }}
{soft_call}
  if (!phase) {{  /* no certified QP: the prepared state is stale, re-initialize */
    ready = 0;
    return 1;
  }}
  for (i = 0; i < {sz.nu}; ++i) u[i] = u_buf[i];
  ready = 2;
  return 0;
}}

int lionmpc_{name}_prepare(void) {{
  const double* in[3];
  double* out[{len(o_out) + 1}];
  double* tmp;
  int i, rc;
  if (ready != 2) return -2;
  in[0] = it_us;
  in[1] = it_s;
  in[2] = cur + {offsets["K"][0]};
  for (i = 0; i < {len(o_out)}; ++i) out[i] = nxt + off_out[i];
  out[{len(o_out)}] = &res;
  rc = lionmpc_{prep}(in, out);
  if (rc != 0 || !(res <= {NEWTON_TOL!r})) {{
    ready = 0;
    return 1;
  }}
  tmp = cur;
  cur = nxt;
  nxt = tmp;
  ready = 1;
  return 0;
}}

int lionmpc_{name}_phase(void) {{ return phase; }}
int lionmpc_{name}_qp_count(void) {{ return n_qp; }}
double lionmpc_{name}_kkt(void) {{ return kkt; }}
double lionmpc_{name}_residual(void) {{ return res; }}

int lionmpc_{name}_get_state(double* state) {{
  if (ready != 1) return -2;
  memcpy(state, cur, sizeof(double) * {n_state});
  return 0;
}}

void lionmpc_{name}_free(void) {{
  lionmpc_{fb}_free();
{free_soft}  lionmpc_{prep}_free();
  ready = 0;
}}
"""
    return "\n".join(h), c


def export_rti(transcription: Any, folder: str | Path, name: str = "nmpc") -> RTIExport:
    """Write the RTI controller of an ``SQPTranscription`` (``rti=True`` or not: the
    Functions are the same) as C into ``folder`` (see the module docstring)."""
    hard, soft = feedback_functions(transcription, name=f"{name}_fb")
    prep = preparation_function(transcription, name=f"{name}_preparation")
    funs = [f for f in (hard, soft) if f is not None] + [prep]
    res = export_c(funs, folder, name=name, harness=False)
    sz = sizes(transcription)
    offsets = _layout(prep)
    hdr, src = _api(name, hard.name(), soft.name() if soft is not None else None,
                    prep.name(), sz, offsets)
    h_path, c_path = res.folder / f"{name}_rti.h", res.folder / f"{name}_rti.c"
    h_path.write_text(hdr)
    c_path.write_text(src)
    return RTIExport(res, name, h_path, c_path, sz, offsets)


def build_library(exp: RTIExport, compiler: str = "gcc", flags: Sequence[str] = ("-O2",),
                  timeout: float = 900.0) -> Path:
    """Compile the controller's sources into object files (``-fPIC``, kept beside them for
    :func:`library_size`) and link them into ``folder/lib<name>.so``."""
    path = shutil.which(compiler)
    if path is None:
        raise ExportError(f"C compiler {compiler!r} not found")
    objects = []
    for src in exp.sources:
        obj = src.with_suffix(".o")
        _run([path, *flags, "-fPIC", "-c", str(src), "-o", str(obj)], timeout)
        objects.append(str(obj))
    lib = exp.export.folder / f"lib{exp.name}.so"
    _run([path, *flags, "-shared", "-o", str(lib), *objects, "-lm"], timeout)
    return lib


def _run(cmd: list[str], timeout: float) -> None:
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, check=False)
    if proc.returncode != 0:
        raise ExportError(f"{' '.join(cmd)} failed: {proc.stderr.strip()[-2000:]}")


def library_size(exp: RTIExport) -> dict[str, int]:
    """Bytes of code (``text``), initialized data (``data``) and zeroed static memory
    (``bss``: work arrays and state buffers) of the object files :func:`build_library`
    compiled, summed (``size``, binutils)."""
    size = shutil.which("size")
    if size is None:
        raise ExportError("the 'size' tool (binutils) is needed to measure code size")
    total = {"text": 0, "data": 0, "bss": 0}
    for src in exp.sources:
        obj = src.with_suffix(".o")
        if not obj.exists():
            raise ExportError(f"{obj} not found: build_library first")
        rows = subprocess.run([size, str(obj)], capture_output=True, text=True,
                              check=True).stdout.splitlines()
        for k, v in zip(("text", "data", "bss"), rows[1].split()[:3], strict=True):
            total[k] += int(v)
    return total


_DP = ctypes.POINTER(ctypes.c_double)


def _ptr(a: np.ndarray) -> Any:
    return a.ctypes.data_as(_DP)


class CRTIController:
    """The compiled RTI controller (:func:`build_library`) through ctypes.

    Timings of the last ``feedback`` / ``prepare`` calls are kept in ``t_feedback`` and
    ``t_prepare`` [s] (wall time of the C call, ctypes conversion included: a few us)."""

    def __init__(self, library: str | Path, exp: RTIExport) -> None:
        self.lib = ctypes.CDLL(str(Path(library).resolve()))
        self.exp, self.sizes, n = exp, exp.sizes, exp.name
        self._f = {k: getattr(self.lib, f"lionmpc_{n}_{k}") for k in
                   ("init", "feedback", "prepare", "phase", "qp_count", "kkt", "residual",
                    "get_state", "free")}
        for k in ("kkt", "residual"):
            self._f[k].restype = ctypes.c_double
        self._f["free"].restype = None
        self._u = np.zeros(max(self.sizes.nu, 1))
        self.t_feedback = self.t_prepare = float("nan")

    def init(self, state: np.ndarray) -> None:
        """Load the prepared state (:func:`lionmpc.codegen.nmpc.prepared_state`)."""
        st = np.ascontiguousarray(state, dtype=float)
        if st.size != self.exp.state_size:
            raise ValueError(f"state must hold {self.exp.state_size} values, got {st.size}")
        if self._f["init"](_ptr(st)) != 0:
            raise ExportError("the C controller's init failed")

    def feedback(self, x0: np.ndarray, u_prev: np.ndarray, v_set: np.ndarray,
                 y_bias: np.ndarray, backoff: np.ndarray) -> tuple[np.ndarray, int]:
        """``(u, status)`` at the sample (``v_set`` (nv, p))."""
        sz = self.sizes
        args = [np.ascontiguousarray(np.ravel(a, order="F"), dtype=float) for a in
                (x0, u_prev, v_set, y_bias, backoff)]
        for a, n, what in zip(args, (sz.nx, sz.nu, sz.nv * sz.p, sz.nb, sz.nb),
                              ("x0", "u_prev", "v_set", "y_bias", "backoff"), strict=True):
            if a.size != n:
                raise ValueError(f"{what} must hold {n} values, got {a.size}")
        ptrs = [_ptr(a) for a in args]
        out = _ptr(self._u)
        t0 = time.perf_counter()
        status = int(self._f["feedback"](*ptrs, out))
        self.t_feedback = time.perf_counter() - t0
        return self._u[: sz.nu].copy(), status

    def prepare(self) -> int:
        t0 = time.perf_counter()
        status = int(self._f["prepare"]())
        self.t_prepare = time.perf_counter() - t0
        return status

    @property
    def phase(self) -> int:
        return int(self._f["phase"]())

    @property
    def qp_count(self) -> int:
        """QPs the last feedback solved (elastic sequence and slack QP)."""
        return int(self._f["qp_count"]())

    @property
    def kkt(self) -> float:
        return float(self._f["kkt"]())

    @property
    def residual(self) -> float:
        return float(self._f["residual"]())

    def state(self) -> np.ndarray:
        st = np.zeros(self.exp.state_size)
        if self._f["get_state"](_ptr(st)) != 0:
            raise ExportError("the C controller holds no prepared state")
        return st

    def close(self) -> None:
        self._f["free"]()


@dataclass
class CLoopResult:
    """:func:`c_closed_loop`: per sample ``k`` the input the C controller applied
    (``u_c``; sample 0: the Python start-up solve's), the Python controller's (``u_py``),
    their C statuses, QP phases and QP counts (sample 0: -1), the Python statuses, the C
    times, the
    plant's largest output values over each interval (``y_max``, plant output order) and
    the Python plan's predicted extremes over the constraint points (``y_con_max``,
    ``y_con_min``, controller model output order)."""

    u_c: np.ndarray
    u_py: np.ndarray
    status_feedback: np.ndarray
    status_prepare: np.ndarray
    phase: np.ndarray
    n_qp: np.ndarray
    kkt: np.ndarray
    py_status: list[str]
    t_feedback: np.ndarray
    t_prepare: np.ndarray
    t_py_feedback: np.ndarray
    t_py_prepare: np.ndarray
    y_max: np.ndarray
    y_con_max: np.ndarray
    y_con_min: np.ndarray


def c_closed_loop(controller: Any, c_ctrl: CRTIController, plant: Any, x0: np.ndarray,
                  z0: np.ndarray, n_steps: int, u0: float | np.ndarray = 0.0,
                  estimator: Callable[[np.ndarray, np.ndarray], tuple] | None = None,
                  ) -> CLoopResult:
    """Drive ``plant`` (a :class:`~lionmpc.models.simulator.Simulator`) with the C
    controller for ``n_steps`` samples; at every sample the Python ``controller`` (an
    :class:`~lionmpc.control.NMPC` with ``transcription="sqp"``, ``rti=True``, the one the
    C code was generated from) computes its input from the same state estimate.

    Sample 0 is the Python controller's converged start-up solve (not part of the C
    code); its prepared linearization initializes the C controller. Every later sample
    applies the C input (the Python one if the C feedback failed: recorded). The bias and
    back-off inputs are zero (``output_correction="off"``, state feedback)."""
    cfg, prob = controller.config, controller.problem
    if cfg.transcription != "sqp" or not cfg.rti:
        raise ValueError("controller must use transcription='sqp' with rti=True")
    if cfg.output_correction != "off":
        raise ValueError("c_closed_loop needs output_correction='off' (the C step gets "
                         "zero bias)")
    if not (isinstance(n_steps, int | np.integer) and n_steps >= 2):
        raise ValueError(f"n_steps must be an integer >= 2, got {n_steps!r}")
    est = estimator if estimator is not None else (lambda x, z: (x, z))
    sz = c_ctrl.sizes
    model = plant.model
    h = model.output_function
    controller.reset()
    u_prev = np.broadcast_to(np.asarray(u0, dtype=float), (sz.nu,)).copy()
    x = np.ravel(np.asarray(x0, dtype=float))
    z = model.consistent_algebraic(x, u_prev, z0)
    zero_b = np.zeros(sz.nb)
    rec: dict[str, list] = {k: [] for k in ("u_c", "u_py", "sf", "sp", "ph", "nq", "kkt",
                                            "py",
                                            "tf", "tp", "tpf", "tpp", "ymax", "ycmax",
                                            "ycmin")}
    for k in range(n_steps):
        t = k * plant.dt
        xh, zh = est(x, z)
        move = controller.step(t, xh, zh, u_prev)
        sol = move.solution
        u_py = np.asarray(move.u, dtype=float)
        rec["py"].append(str(sol.status))
        rec["tpf"].append(float(sol.solve_time))
        rec["tpp"].append(float(getattr(sol, "preparation_time", np.nan)))
        y_con = np.asarray(sol.y_con, dtype=float) if sol.y_con is not None else None
        nan_y = np.full(len(controller.model.output_names), np.nan)
        rec["ycmax"].append(np.max(y_con, axis=0) if y_con is not None else nan_y)
        rec["ycmin"].append(np.min(y_con, axis=0) if y_con is not None else nan_y)
        if k == 0:
            c_ctrl.init(prepared_state(controller.transcription))
            u, sf, sp, ph, nq, kk, tf, tp = u_py, -1, -1, -1, -1, np.nan, np.nan, np.nan
        else:
            v_set = np.asarray(prob.setpoint_horizon(t), dtype=float).T
            u_c, sf = c_ctrl.feedback(xh, u_prev, v_set, zero_b, zero_b)
            ph, nq, kk, tf = c_ctrl.phase, c_ctrl.qp_count, c_ctrl.kkt, c_ctrl.t_feedback
            sp = c_ctrl.prepare() if sf == 0 else -2
            tp = c_ctrl.t_prepare if sf == 0 else np.nan
            u = u_c if sf == 0 else u_py
            if sp != 0:  # re-initialize from the Python controller's preparation
                c_ctrl.init(prepared_state(controller.transcription))
        for key, v in (("u_c", u), ("u_py", u_py), ("sf", sf), ("sp", sp), ("ph", ph),
                       ("nq", nq), ("kkt", kk), ("tf", tf), ("tp", tp)):
            rec[key].append(v)
        Xs, Zs, z_start = plant.step_dense(x, z, u)
        y = [np.asarray(h(x, z_start, u)).ravel()] + [np.asarray(h(xs, zs, u)).ravel()
                                                       for xs, zs in zip(Xs, Zs, strict=True)]
        rec["ymax"].append(np.max(np.array(y), axis=0))
        x, z = np.ravel(Xs[-1]).copy(), np.ravel(Zs[-1]).copy()
        u_prev = np.asarray(u, dtype=float).copy()
    return CLoopResult(
        u_c=np.array(rec["u_c"]), u_py=np.array(rec["u_py"]),
        status_feedback=np.array(rec["sf"]), status_prepare=np.array(rec["sp"]),
        phase=np.array(rec["ph"]), n_qp=np.array(rec["nq"]), kkt=np.array(rec["kkt"]),
        py_status=rec["py"],
        t_feedback=np.array(rec["tf"]), t_prepare=np.array(rec["tp"]),
        t_py_feedback=np.array(rec["tpf"]), t_py_prepare=np.array(rec["tpp"]),
        y_max=np.array(rec["ymax"]), y_con_max=np.array(rec["ycmax"]),
        y_con_min=np.array(rec["ycmin"]))
