"""The real-time-iteration step of ``transcription="sqp"`` as code-generable CasADi Functions.

:class:`~lionmpc.control.sqp.SQPTranscription` with ``rti=True`` runs, per sample, a
*feedback* (the condensed QP of the linearization prepared after the previous sample, at
the measured state) and then a *preparation* of the next sample (evaluation of the new
plan, shift, Newton solves, linearization and condensing). This module writes both as
CasADi Functions without Python in them (``fast_newton``, ``qrqp``), so that
:func:`lionmpc.codegen.rti.export_rti` can generate the whole step as C:

* :func:`feedback_functions`: ``(prepared..., Us, S, x0, u_prev, v_set, y_bias, backoff)
  -> (u, Us_new, S_new, kkt)``, twice: the *bound-exact* QP and the *soft* QP (below);
* :func:`preparation_function`: ``(Us, S, K) -> (prepared..., Us, S, K, res)``.

**The QP.** The transcription's QP has one slack per bound row with the exact L1 penalty
``c`` (``cost_scale * soft_penalty``) and no curvature in the slacks. ``qrqp`` (CasADi's
code-generable active-set solver) fails on it where the bounds become active: with zero
curvature every slack that leaves its bound needs its row active and vice versa, so most
working sets have a singular KKT matrix, and after adding a row qrqp found no constraint
whose removal restores regularity (``Sing 2``, no index) and stopped at its iteration limit
(measured on the thin film, sample 10 of the closed loop in ``tests/codegen``, with the
QP's own sparsity; the same QP with dense matrices happened to succeed). Adding
curvature to the slacks does not help (it then fails on 7-14 of 19 samples, and
reports success with wrong solutions at large curvature). Instead the feedback solves

1. the *bound-exact* QP: the same QP without slacks (rows as hard constraints), strictly
   convex in the moves when the condensed residual Jacobian has full column rank; by the
   exact-penalty argument, when it is feasible and its row multipliers are at most
   ``c``, ``(dU, s = 0)`` with slack multipliers ``side * lam - c`` satisfies the soft
   QP's KKT conditions: it *is* the soft QP's solution (unique in ``dU``);
2. only if that certificate fails (linearized bounds infeasible, or a multiplier above
   ``c``), the soft QP itself by ``qrqp``.

Each returns ``kkt``, the soft QP's KKT error at the returned point (primal infeasibility,
and stationarity and complementarity relative to ``1 + |g| + |lam|``; ``inf`` for non-finite
values): qrqp's own success flag is not trusted (it is not returned by generated code, and
qrqp claimed success on wrong points in the experiments above). ``kkt <= 1e-8`` accepts.

``u`` is the input to apply (the first move in input units, clipped to the input bounds as
:class:`~lionmpc.control.NMPC` clips it), ``Us_new``/``S_new`` the iterate after the
step (moves; shooting nodes expanded by the condensed sensitivities, first node the
measured state), as ``SQPTranscription._rti_feedback`` computes them.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np

from lionmpc.control.sqp.functions import NEWTON_FAIL

#: qrqp options of the generated QPs (quiet; failures are judged by the KKT error)
QRQP_OPTIONS = {"print_iter": False, "print_header": False, "print_info": False,
                "error_on_fail": False}

#: the prepared linearization the feedback needs (outputs of ``prepare``)
PREPARED = ("rho0", "Jx", "Ju", "yb0", "Yx", "Yu", "Tx", "Tu", "t")

#: inputs of the feedback Functions
FEEDBACK_IN = (*PREPARED, "Us", "S", "x0", "u_prev", "v_set", "y_bias", "backoff")

#: outputs of the feedback Functions
FEEDBACK_OUT = ("u", "Us_new", "S_new", "kkt")

#: a KKT error up to this accepts a QP solution
KKT_TOL = 1e-8

#: a Newton residual above this fails the preparation (the transcription's threshold)
NEWTON_TOL = NEWTON_FAIL


def kkt_error(h: Any, g: Any, a: Any, lba: Any, uba: Any, lbx: Any, ubx: Any, x: Any,
              lam_x: Any, lam_a: Any) -> Any:
    """KKT error of ``min 1/2 x'hx + g'x, lba <= ax <= uba, lbx <= x <= ubx`` at ``(x,
    lam_x, lam_a)`` (CasADi's sign convention: positive multipliers on upper bounds):
    ``max(primal infeasibility, (stationarity, complementarity) / (1 + |g| + |lam|))``
    (infinity norms), ``inf`` if anything is not finite."""
    ax = ca.mtimes(a, x)
    v, lb, ub = ca.vertcat(x, ax), ca.vertcat(lbx, lba), ca.vertcat(ubx, uba)
    lam = ca.vertcat(lam_x, lam_a)
    pr = ca.mmax(ca.fmax(ca.fmax(lb - v, v - ub), 0))
    st = ca.norm_inf(ca.mtimes(h, x) + g + ca.mtimes(a.T, lam_a) + lam_x)
    comp = ca.mmax(ca.vertcat(ca.fmax(lam, 0) * ca.fmin(ub - v, 1),
                              ca.fmax(-lam, 0) * ca.fmin(v - lb, 1)))
    scale = 1 + ca.norm_inf(g) + ca.norm_inf(lam)
    err = ca.fmax(pr, ca.fmax(st, comp) / scale)
    finite = ca.sum1(ca.fabs(ca.vertcat(v, lam))) < np.inf
    return ca.if_else(finite, err, np.inf)


@dataclass(frozen=True)
class RTISizes:
    """Sizes of the RTI step (of :func:`prepared_layout`): model ``nx, nu``, horizon ``p,
    m``, collocation unknowns per interval ``nk``, bounded outputs ``nb``, controlled
    outputs ``nv``, bound rows ``n_rows`` and slacks ``n_slack`` (0: hard bounds)."""

    nx: int
    nu: int
    p: int
    m: int
    nk: int
    nb: int
    nv: int
    n_rows: int
    n_slack: int


def sizes(transcription: Any) -> RTISizes:
    """The :class:`RTISizes` of an ``SQPTranscription``."""
    lay, prob = transcription.lay, transcription.problem
    soft = transcription.config.soft_constraints and lay.n_rows > 0
    return RTISizes(lay.nx, lay.nu, lay.p, lay.m, lay.nk, len(prob.bounded_index),
                    len(prob.controlled_index), lay.n_rows, lay.n_rows if soft else 0)


def _check(transcription: Any) -> None:
    from lionmpc.control.sqp import SQPTranscription

    if not isinstance(transcription, SQPTranscription):
        raise TypeError("transcription must be an SQPTranscription (NMPCConfig("
                        f"transcription='sqp')), got {type(transcription).__name__}")
    fns = transcription.fns
    if any(getattr(fns, k).class_name() == "External" for k in ("feedback", "prepare",
                                                                 "evaluate")):
        raise ValueError("the transcription's Functions are compiled (NMPCConfig.jit=True): "
                         "build it with jit=False to generate C code")


def _feedback(transcription: Any, name: str, soft_qp: bool) -> ca.Function:
    fb = transcription.fns.feedback
    lay, sz = transcription.lay, sizes(transcription)
    nU, nx, p = lay.nu * lay.m, lay.nx, lay.p
    fb_in = fb.name_in()
    prep_sp = transcription.fns.prepare
    ins = {}
    for k in FEEDBACK_IN:
        if k in PREPARED:
            ins[k] = ca.MX.sym(k, prep_sp.sparsity_out(k))
        elif k == "S":
            ins[k] = ca.MX.sym("S", nx, p)
        else:
            ins[k] = ca.MX.sym(k, fb.sparsity_in(fb_in.index(k)))
    args = {k: ins[k] for k in fb_in if k in ins}
    args["s0"] = ins["S"][:, 0]
    q = fb.call(args)
    h, g, a = q["h"], q["g"], q["a"]
    lba, uba, lbx, ubx = q["lba"], q["uba"], q["lbx"], q["ubx"]
    nsl = sz.n_slack
    if soft_qp or nsl == 0:
        qp = ca.conic(f"{name}_qp", "qrqp", {"h": h.sparsity(), "a": a.sparsity()},
                      QRQP_OPTIONS)
        sol = qp(h=h, g=g, a=a, lba=lba, uba=uba, lbx=lbx, ubx=ubx)
        w, lam_x, lam_a = sol["x"], sol["lam_x"], sol["lam_a"]
    else:  # the bound-exact QP over the moves; the slacks' multipliers from stationarity
        hU, gU, aU = h[:nU, :nU], g[:nU], a[:, :nU]
        qp = ca.conic(f"{name}_qp", "qrqp", {"h": hU.sparsity(), "a": aU.sparsity()},
                      QRQP_OPTIONS)
        sol = qp(h=hU, g=gU, a=aU, lba=lba, uba=uba, lbx=lbx[:nU], ubx=ubx[:nU])
        lam_a = sol["lam_a"]
        side = -a[:, nU:] @ ca.DM.ones(nsl, 1)   # the slack columns are -side_r e_r
        w = ca.vertcat(sol["x"], ca.DM.zeros(nsl, 1))
        lam_x = ca.vertcat(sol["lam_x"], side * lam_a - g[nU:])
    kkt = kkt_error(h, g, a, lba, uba, lbx, ubx, w, lam_x, lam_a)
    dUs = w[:nU]
    Us_new = ins["Us"] + ca.reshape(dUs, lay.nu, lay.m)
    prob = transcription.problem
    u_scale = ca.DM(np.asarray(prob.u_scale, dtype=float).ravel())
    u = ca.fmin(ca.fmax(Us_new[:, 0] * u_scale, ca.DM(prob.u_lb)), ca.DM(prob.u_ub))
    S = ins["S"]
    dx0 = ins["x0"] - S[:, 0]
    if p > 1:
        dS = ins["Tx"] @ dx0 + ins["Tu"] @ dUs + ins["t"]
        S_new = ca.horzcat(ins["x0"], S[:, 1:] + ca.reshape(dS, nx, p - 1))
    else:
        S_new = ins["x0"]
    return ca.Function(name, [ins[k] for k in FEEDBACK_IN], [u, Us_new, S_new, kkt],
                       list(FEEDBACK_IN), list(FEEDBACK_OUT))


def feedback_functions(transcription: Any, name: str = "nmpc_feedback"
                       ) -> tuple[ca.Function, ca.Function | None]:
    """``(bound-exact feedback, soft feedback)`` (see the module docstring); the second is
    None when the problem has no slacks (hard bounds: the QP is the bound-exact one)."""
    _check(transcription)
    hard = _feedback(transcription, name, soft_qp=False)
    soft = (_feedback(transcription, f"{name}_soft", soft_qp=True)
            if sizes(transcription).n_slack else None)
    return hard, soft


def preparation_function(transcription: Any, name: str = "nmpc_prepare") -> ca.Function:
    """The preparation of the next sample, ``(Us, S, K) -> (rho0, ..., t, Us, S, K, res)``.

    From the iterate after the feedback (``Us_new``, ``S_new`` and the prepared ``K`` as
    Newton guesses): the Newton solves of the new plan (``evaluate``), the shift by one
    interval (moves clipped to the input bounds, last interval repeated, first node the
    model's prediction of the next state), and ``prepare`` there (Newton solves,
    linearization, condensing); ``res`` is the largest Newton residual of both (the
    preparation failed when it is above :data:`NEWTON_TOL` or not finite), as
    ``SQPTranscription._prepare_next`` does it."""
    _check(transcription)
    fns, lay, prob = transcription.fns, transcription.lay, transcription.problem
    nx, nu, p, m, nk = lay.nx, lay.nu, lay.p, lay.m, lay.nk
    Us, S, K = ca.MX.sym("Us", nu, m), ca.MX.sym("S", nx, p), ca.MX.sym("K", nk, p)
    us = ca.DM(np.asarray(prob.u_scale, dtype=float).ravel())
    U = ca.diag(us) @ Us
    Ui = ca.horzcat(*[U[:, min(i, m - 1)] for i in range(p)])
    K_e, _, _, res_e = fns.evaluate(K, S, Ui)
    dne = (nk - lay.nz) // (nx + lay.nz)

    def x_end(Kc: Any) -> Any:  # lionmpc.control.sqp.iterate.x_end_of
        return Kc[nx * (dne - 1):nx * dne, :]

    lb = ca.DM(np.asarray(prob.u_lb / prob.u_scale, dtype=float).ravel())
    ub = ca.DM(np.asarray(prob.u_ub / prob.u_scale, dtype=float).ravel())
    Us_s = ca.horzcat(Us[:, 1:], Us[:, -1:])
    Us_s = ca.fmin(ca.fmax(Us_s, ca.repmat(lb, 1, m)), ca.repmat(ub, 1, m))
    S_s = ca.horzcat(x_end(K_e[:, :1]), S[:, 2:], x_end(K_e[:, -1:]))[:, :p] if p > 1 \
        else x_end(K_e[:, :1])
    K_s = ca.horzcat(K_e[:, 1:], K_e[:, -1:])
    out = fns.prepare(Kg=K_s, S=S_s, Us=Us_s)
    res = ca.fmax(ca.mmax(res_e), ca.mmax(out["res"]))
    finite = ca.sum1(ca.fabs(ca.vertcat(ca.vec(out["K"]), *[ca.vec(out[k]) for k in
                                                                 PREPARED]))) < np.inf
    res = ca.if_else(finite, res, np.inf)
    return ca.Function(name, [Us, S, K], [*[out[k] for k in PREPARED], Us_s, S_s, out["K"],
                                          res],
                       ["Us", "S", "K"], [*PREPARED, "Us_next", "S_next", "K_next", "res"])


def prepared_state(transcription: Any) -> np.ndarray:
    """The transcription's prepared linearization (after a ``solve`` with ``rti=True``)
    packed as the C controller's state (:func:`lionmpc.codegen.rti.export_rti`):
    ``rho0, Jx, Ju, yb0, Yx, Yu, Tx, Tu, t, Us, S, K`` (each column-major)."""
    prepared = transcription._prepared  # the start-up hand-over from the Python solve
    if prepared is None:
        raise ValueError("the transcription has no prepared linearization (solve a sample "
                         "with NMPCConfig(rti=True) first)")
    it, prep = prepared.it, prepared.prep
    fn = transcription.fns.prepare
    # the structural nonzeros of each output (column-major), as the C arrays hold them
    parts = [np.ravel(np.asarray(prep[k], dtype=float), order="F")[
        np.asarray(fn.sparsity_out(k).find(), dtype=int)] for k in PREPARED]
    parts += [np.ravel(v, order="F") for v in (it.Us, it.S, it.K)]
    return np.concatenate(parts)


def qp_solution(hard: ca.Function, soft: ca.Function | None, args: list[Any]
                ) -> tuple[list[np.ndarray], int]:
    """The feedback as the generated C runs it, in CasADi's virtual machine:
    ``(outputs of the accepted Function, phase)`` (phase 1 bound-exact, 2 soft, 0
    neither accepted: then the soft Function's outputs)."""
    out = [np.asarray(v, dtype=float) for v in hard(*args)]
    if out[3].item() <= KKT_TOL:
        return out, 1
    if soft is None:
        return out, 0
    out = [np.asarray(v, dtype=float) for v in soft(*args)]
    return out, 2 if out[3].item() <= KKT_TOL else 0


def nmpc_functions(transcription: Any) -> list[ca.Function]:
    """The Functions an embedded RTI controller runs: ``[feedback (bound-exact),
    feedback (soft; absent with hard bounds), preparation]``, for :func:`export_c`."""
    hard, soft = feedback_functions(transcription)
    return [f for f in (hard, soft) if f is not None] + [preparation_function(transcription)]
