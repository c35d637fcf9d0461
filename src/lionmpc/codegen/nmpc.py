"""The real-time-iteration step of ``transcription="sqp"`` as code-generable CasADi Functions.

:class:`~lionmpc.control.sqp.SQPTranscription` with ``rti=True`` runs, per sample, a
*feedback* (the condensed QP of the linearization prepared after the previous sample, at
the measured state) and then a *preparation* of the next sample (evaluation of the new
plan, shift, Newton solves, linearization and condensing). This module writes both as
CasADi Functions without Python in them (``fast_newton``, ``qrqp``), so that
:func:`lionmpc.codegen.rti.export_rti` can generate the whole step as C:

* :func:`feedback_functions`: the *elastic* feedback ``(prepared..., Us, S, x0, u_prev,
  v_set, y_bias, backoff, E) -> (u, Us_new, S_new, kkt, E_next)`` and the *slack-QP*
  feedback (the same without ``E``, ``E_next``);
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
a sequence of QPs over the moves only (strictly convex when the condensed residual
Jacobian has full column rank), for a working set ``E`` of *elastic* rows:

1. ``E`` empty, the *bound-exact* QP: every row a hard constraint. By the exact-penalty
   argument, when it is feasible and its row multipliers are at most ``c``, ``(dU, s =
   0)`` with slack multipliers ``side * lam - c`` satisfies the slack QP's KKT
   conditions: it *is* the slack QP's solution (unique in ``dU``);
2. otherwise the *elastic* QPs (an exact-penalty active set): a row in ``E`` has no
   bound, its penalty ``c * side * (y_r - b_r)`` enters the gradient (its slack is the
   violation, its multiplier ``c``); the next ``E`` adds the bound-exact rows whose
   multiplier exceeds ``c`` and drops the elastic rows the moves do not violate (so the
   next QP is feasible: the current point satisfies its rows); a failed QP (infeasible
   bound-exact rows) releases every row. At most :func:`elastic_iterations` QPs; the
   sequence stops when ``E`` repeats;
3. only if none is certified, the slack QP itself by ``qrqp``.

Each returns ``kkt``, the slack QP's KKT error at the returned point (:func:`kkt_error`:
primal infeasibility, stationarity per component relative to its own row's terms,
complementarity; ``inf`` for NaN or infinite values): qrqp's own success flag is not
trusted (it is not returned by generated code, and qrqp claimed success on wrong points
in the experiments above). ``kkt <= 1e-8`` accepts. Measured on the thin film (5
penalties 1e-3..1e4, 8 initial states, 3 back-offs, 2 state errors: 240 feedbacks):
every one certified by phase 1 (30) or 2 (210, with 2-6 QPs), ``|dU - qpOASES| <=
1.4e-14``; before (qrqp on the slack QP as phase 2) the feedback failed on 6 of the
review's 20 (penalty 1e-2..1e4, 5 initial states), all with penalty <= 1.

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

from lionmpc.codegen.nan_safe import all_finite
from lionmpc.control.sqp.functions import NEWTON_FAIL
from lionmpc.control.sqp.qp import KKT_TOL, kkt_error

#: qrqp options of the generated QPs (quiet; failures are judged by the KKT error)
QRQP_OPTIONS = {"print_iter": False, "print_header": False, "print_info": False,
                "error_on_fail": False}

#: the prepared linearization the feedback needs (outputs of ``prepare``)
PREPARED = ("rho0", "Jx", "Ju", "yb0", "Yx", "Yu", "Tx", "Tu", "t")

#: inputs of the feedback Functions
FEEDBACK_IN = (*PREPARED, "Us", "S", "x0", "u_prev", "v_set", "y_bias", "backoff")

#: outputs of the feedback Functions
FEEDBACK_OUT = ("u", "Us_new", "S_new", "kkt")

#: inputs / outputs of the elastic feedback: the working set ``E`` (1: elastic row)
ELASTIC_IN = (*FEEDBACK_IN, "E")
ELASTIC_OUT = (*FEEDBACK_OUT, "E_next")

#: the most QPs of the elastic sequence per feedback (bound-exact QP included)
MAX_ELASTIC = 8

#: a row violated by more than this (the QP's units) at the bound-exact QP's point
#: becomes elastic
VIOL_TOL = 1e-9

#: a Newton residual above this fails the preparation (the transcription's threshold)
NEWTON_TOL = NEWTON_FAIL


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
    nsl = sz.n_slack
    ins = {}
    for k in FEEDBACK_IN:
        if k in PREPARED:
            ins[k] = ca.MX.sym(k, prep_sp.sparsity_out(k))
        elif k == "S":
            ins[k] = ca.MX.sym("S", nx, p)
        else:
            ins[k] = ca.MX.sym(k, fb.sparsity_in(fb_in.index(k)))
    ins["E"] = ca.MX.sym("E", nsl)
    args = {k: ins[k] for k in fb_in if k in ins}
    args["s0"] = ins["S"][:, 0]
    q = fb.call(args)
    h, g, a = q["h"], q["g"], q["a"]
    lba, uba, lbx, ubx = q["lba"], q["uba"], q["lbx"], q["ubx"]
    E_next = ca.MX(0, 1)
    if soft_qp or nsl == 0:
        qp = ca.conic(f"{name}_qp", "qrqp", {"h": h.sparsity(), "a": a.sparsity()},
                      QRQP_OPTIONS)
        sol = qp(h=h, g=g, a=a, lba=lba, uba=uba, lbx=lbx, ubx=ubx)
        w, lam_x, lam_a = sol["x"], sol["lam_x"], sol["lam_a"]
    else:  # the elastic QP over the moves (E = 0: bound-exact); the rest from it
        E = ins["E"]
        side = np.array([float(r[3]) for r in lay.rows])
        hU, gU, aU, gs = h[:nU, :nU], g[:nU], a[:, :nU], g[nU:]
        # elastic rows: no bound, their penalty c * violation linear in the moves
        gE = gU + aU.T @ (ca.DM(side) * E * gs)
        lbE, ubE, bnd = [], [], []
        for r in range(nsl):
            on = E[r] > 0.5
            if side[r] > 0:  # upper row y <= b
                bnd.append(uba[r])
                lbE.append(lba[r])
                ubE.append(ca.if_else(on, np.inf, uba[r]))
            else:            # lower row y >= b
                bnd.append(lba[r])
                lbE.append(ca.if_else(on, -np.inf, lba[r]))
                ubE.append(uba[r])
        lbE, ubE, bnd = ca.vertcat(*lbE), ca.vertcat(*ubE), ca.vertcat(*bnd)
        qp = ca.conic(f"{name}_qp", "qrqp", {"h": hU.sparsity(), "a": aU.sparsity()},
                      QRQP_OPTIONS)
        sol = qp(h=hU, g=gE, a=aU, lba=lbE, uba=ubE, lbx=lbx[:nU], ubx=ubx[:nU])
        dU = sol["x"]
        viol = ca.DM(side) * (aU @ dU - bnd)  # > 0: the row violated by the moves
        slack = E * ca.fmax(viol, 0)
        lam_a = sol["lam_a"] + ca.DM(side) * E * gs  # the slack QP's row multipliers
        w = ca.vertcat(dU, slack)
        lam_x = ca.vertcat(sol["lam_x"], ca.DM(side) * lam_a - gs)
        # the next working set: a bound-exact row whose multiplier exceeds the penalty
        # becomes elastic, an elastic row the moves do not violate becomes bound-exact
        # again (so that the next QP is feasible: this point satisfies its rows); if
        # this QP failed (infeasible: the point violates a bound-exact row or an input
        # bound), every row becomes elastic (the generated code returns no outputs
        # then; its driver sets that working set itself)
        sl = ca.DM(side) * lam_a
        box = ca.fmax(ca.fmax(lbx[:nU] - dU, dU - ubx[:nU]), 0)
        failed = ca.logic_or(ca.mmax(ca.vertcat((1 - E) * viol, box, 0)) > VIOL_TOL,
                             ca.sum1(ca.fabs(ca.vertcat(dU, sol["lam_a"]))) >= np.inf)
        E_keep = ca.if_else(E > 0.5, viol >= -VIOL_TOL, sl > gs)
        E_next = ca.if_else(failed, ca.DM.ones(nsl), E_keep)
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
    outs = [u, Us_new, S_new, kkt]
    if soft_qp:
        return ca.Function(name, [ins[k] for k in FEEDBACK_IN], outs, list(FEEDBACK_IN),
                           list(FEEDBACK_OUT))
    return ca.Function(name, [ins[k] for k in ELASTIC_IN], [*outs, E_next],
                       list(ELASTIC_IN), list(ELASTIC_OUT))


def feedback_functions(transcription: Any, name: str = "nmpc_feedback"
                       ) -> tuple[ca.Function, ca.Function | None]:
    """``(elastic feedback, soft feedback)`` (see the module docstring); the second is
    None when the problem has no slacks (hard bounds: the QP is the bound-exact one, and
    the first Function's ``E`` is empty)."""
    _check(transcription)
    hard = _feedback(transcription, name, soft_qp=False)
    soft = (_feedback(transcription, f"{name}_soft", soft_qp=True)
            if sizes(transcription).n_slack else None)
    return hard, soft


def elastic_iterations(n_slack: int) -> int:
    """The most elastic QPs one feedback solves (the first is the bound-exact QP):
    ``max(MAX_ELASTIC, 2 n_slack + 2)`` with slacks, 1 without."""
    return max(MAX_ELASTIC, 2 * n_slack + 2) if n_slack else 1


def preparation_function(transcription: Any, name: str = "nmpc_prepare") -> ca.Function:
    """The preparation of the next sample, ``(Us, S, K) -> (rho0, ..., t, Us, S, K, res)``.

    From the iterate after the feedback (``Us_new``, ``S_new`` and the prepared ``K`` as
    Newton guesses): the Newton solves of the new plan (``evaluate``), the shift by one
    interval (moves clipped to the input bounds, last interval repeated with its
    collocation states translated by its state change, first node the model's
    prediction of the next state), and ``prepare`` there (Newton solves,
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
    # the repeated last interval's collocation states translated by its state change
    # (lionmpc.control.sqp.iterate.Numerics.shifted)
    move = ca.vertcat(ca.repmat(x_end(K_e[:, -1:]) - S[:, -1], dne, 1),
                      ca.MX.zeros(nk - nx * dne, 1))
    K_s = ca.horzcat(K_e[:, 1:], K_e[:, -1:] + move)
    out = fns.prepare(Kg=K_s, S=S_s, Us=Us_s)
    res = ca.fmax(ca.mmax(res_e), ca.mmax(out["res"]))
    res = ca.if_else(all_finite(out["K"], *[out[k] for k in PREPARED]), res, np.inf)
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
                ) -> tuple[list[np.ndarray], int, int]:
    """The feedback as the generated C runs it, in CasADi's virtual machine (``args``:
    the :data:`FEEDBACK_IN` values): ``(outputs of the accepted Function, phase, number
    of QPs solved)``; phase 1 bound-exact, 2 elastic, 3 slack QP, 0 none accepted (then
    the slack QP's outputs, or the last elastic ones without slacks). One difference:
    where qrqp fails, the generated code returns no outputs and its driver releases
    every row, here ``E_next`` does so when the failed QP's point violates a bound-exact
    row or an input bound (a failure at a feasible point keeps the multipliers' rule)."""
    n_e = hard.size1_in("E")
    E = np.zeros(n_e)
    n_qp = 0
    for it in range(elastic_iterations(n_e)):
        out = [np.asarray(v, dtype=float) for v in hard(*args, E)]
        n_qp += 1
        if out[3].item() <= KKT_TOL:
            return out[:4], 1 if it == 0 else 2, n_qp
        E_next = np.ravel(out[4])
        if np.array_equal(E_next, E):
            break
        E = E_next
    if soft is None:
        return out[:4], 0, n_qp
    out = [np.asarray(v, dtype=float) for v in soft(*args)]
    return out, 3 if out[3].item() <= KKT_TOL else 0, n_qp + 1


def nmpc_functions(transcription: Any) -> list[ca.Function]:
    """The Functions an embedded RTI controller runs: ``[feedback (bound-exact),
    feedback (soft; absent with hard bounds), preparation]``, for :func:`export_c`."""
    hard, soft = feedback_functions(transcription)
    return [f for f in (hard, soft) if f is not None] + [preparation_function(transcription)]
