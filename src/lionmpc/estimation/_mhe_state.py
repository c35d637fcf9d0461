"""Diagnostics and checkpoints (``get_state``/``set_state``) of
:class:`~lionmpc.estimation.mhe.MovingHorizonEstimator`, its methods of the same names
delegate here, and its argument checks (kept apart to keep ``mhe.py`` short)."""

from __future__ import annotations

import numbers
from typing import TYPE_CHECKING, Any

import numpy as np

from lionmpc.estimation.ekf import _cov

if TYPE_CHECKING:
    from lionmpc.estimation.mhe import MovingHorizonEstimator


def _text(exc: BaseException, n: int = 120) -> str:
    """An exception's message on one line, at most ``n`` characters."""
    return " ".join(str(exc).split())[:n]


def _int_in(name: str, value: Any, lo: int, hi: int) -> int:
    if isinstance(value, bool) or not isinstance(value, numbers.Integral) or not (
            lo <= value <= hi):
        raise ValueError(f"{name} must be an integer in [{lo}, {hi}], got {value!r}")
    return int(value)


def _pd(name: str, value: Any, n: int) -> np.ndarray:
    """A covariance that must be invertible (the MHE weighs with its inverse)."""
    a = _cov(name, value, n)
    if np.min(np.linalg.eigvalsh(a)) <= 1e-300:
        raise ValueError(f"{name} must be positive definite for the MHE (its inverse is a "
                         "weight of the cost)")
    return a


def _vector(name: str, value: Any, n: int) -> np.ndarray:
    a = np.ravel(np.asarray(value, dtype=float))
    if a.size != n or not np.all(np.isfinite(a)):
        raise ValueError(f"{name} must hold {n} finite values, got {a.size} value(s)")
    return a.copy()


def diagnostics(mhe: MovingHorizonEstimator) -> dict[str, float | str]:
    """The last sample: ``"innovation <name>"`` per measured output (measured minus
    predicted, output units), ``"NIS"``, ``"innovation std <name>"``, and the MHE's
    ``"iterations"``, ``"solve time [s]"``, ``"status"``, ``"objective"``,
    ``"window"`` (samples), ``"failed solves"`` and ``"skipped updates"``; NaN before
    the first sample."""
    last = mhe._last
    nu, S = last.get("innovation"), last.get("S")
    out: dict[str, float | str] = {}
    nan = float("nan")
    for i, name in enumerate(mhe.measured):
        out[f"innovation {name}"] = float(nu[i]) if nu is not None else nan
    ok = nu is not None and S is not None and np.all(np.isfinite(S))
    out["NIS"] = float(nu @ np.linalg.solve(S, nu)) if ok else nan
    for i, name in enumerate(mhe.measured):
        out[f"innovation std {name}"] = float(np.sqrt(S[i, i])) if ok else nan
    out["iterations"] = float(last.get("iterations", nan))
    out["solve time [s]"] = float(last.get("solve_time", nan))
    out["status"] = str(last.get("status", ""))
    out["objective"] = float(last.get("objective", nan))
    out["window"] = float(last.get("window", 0))
    out["failed solves"] = float(mhe.failed_solves)
    out["skipped updates"] = float(mhe.skipped_updates)
    return out


def get_state(mhe: MovingHorizonEstimator) -> dict[str, Any]:
    """Everything :meth:`observe` depends on besides the model (copies): estimate,
    covariance, arrival prior, the window's data, the warm start, histories."""
    return {"x": mhe.x.copy(), "z": mhe.z.copy(), "P": mhe.P.copy(),
            "x_bar": mhe.x_bar.copy(), "P_bar": mhe.P_bar.copy(),
            "Y": mhe._Y.copy(), "U": mhe._U.copy(),
            "w": None if mhe._w is None else mhe._w.copy(),
            "lam_x": None if mhe._lam is None else mhe._lam[0].copy(),
            "lam_g": None if mhe._lam is None else mhe._lam[1].copy(),
            "A": None if mhe._lin is None else np.array(mhe._lin[0]).reshape(
                -1, mhe.nx, mhe.nx),
            "C": None if mhe._lin is None else np.array(mhe._lin[1]).reshape(
                -1, mhe.ny, mhe.nx),
            "started": bool(mhe._started),
            "innovations": np.array(mhe.innovations, dtype=float).reshape(
                len(mhe.innovations), mhe.ny),
            "statuses": list(mhe.statuses), "iterations": list(mhe.iterations),
            "solve_times": list(mhe.solve_times),
            "failed_solves": int(mhe.failed_solves),
            "skipped_updates": int(mhe.skipped_updates)}


def set_state(mhe: MovingHorizonEstimator, state: dict[str, Any]) -> None:
    """Restore a :meth:`get_state` snapshot (shapes and finiteness checked first)."""
    nx, nz = mhe.nx, mhe.nz
    x = np.ravel(np.asarray(state["x"], dtype=float))
    z = np.ravel(np.asarray(state["z"], dtype=float))
    xb = np.ravel(np.asarray(state["x_bar"], dtype=float))
    P = np.asarray(state["P"], dtype=float)
    Pb = np.asarray(state["P_bar"], dtype=float)
    Y = np.asarray(state["Y"], dtype=float).reshape(-1, mhe.ny)
    U = np.asarray(state["U"], dtype=float).reshape(-1, mhe.nu)
    w = None if state.get("w") is None else np.ravel(np.asarray(state["w"], dtype=float))
    if (x.size != nx or z.size != nz or xb.size != nx or P.shape != (nx, nx)
            or Pb.shape != (nx, nx) or Y.shape[0] != U.shape[0] or Y.shape[0] > mhe.N
            or (w is not None and w.size != mhe._nlp.nw)):
        raise ValueError(f"MHE state: x, x_bar need {nx}, z {nz} entries, P and P_bar "
                         f"{nx}x{nx}, Y and U at most N = {mhe.N} rows each, w "
                         f"{mhe._nlp.nw} entries")
    lin = None
    if state.get("A") is not None and state.get("C") is not None:
        A = np.asarray(state["A"], dtype=float).reshape(-1, nx, nx)
        Cs = np.asarray(state["C"], dtype=float).reshape(-1, mhe.ny, nx)
        if A.shape[0] != Cs.shape[0] - 1:
            raise ValueError("MHE state: A needs one matrix fewer than C")
        lin = ([a.copy() for a in A], [c.copy() for c in Cs])
    lam = None
    if state.get("lam_x") is not None and state.get("lam_g") is not None:
        lam = (np.ravel(np.asarray(state["lam_x"], dtype=float)),
               np.ravel(np.asarray(state["lam_g"], dtype=float)))
        if lam[0].size != mhe._nlp.nw or lam[1].size != mhe._nlp.lbg.size:
            raise ValueError(f"MHE state: lam_x needs {mhe._nlp.nw}, lam_g "
                             f"{mhe._nlp.lbg.size} entries")
    arrays = [x, z, xb, P, Pb, Y, U] + (list(lam) if lam is not None else []) + (
        [w] if w is not None else []) + ([*lin[0], *lin[1]] if lin is not None else [])
    if not all(np.all(np.isfinite(a)) for a in arrays):
        raise ValueError("MHE state must be finite")
    innov = np.asarray(state.get("innovations", np.zeros((0, mhe.ny))),
                       dtype=float).reshape(-1, mhe.ny)
    mhe.x, mhe.z, mhe.P, mhe.x_bar, mhe.P_bar = x.copy(), z.copy(), P.copy(), \
        xb.copy(), Pb.copy()
    mhe._Y, mhe._U, mhe._w = Y.copy(), U.copy(), None if w is None else w.copy()
    mhe._lin, mhe._lam = lin, lam
    mhe._started = bool(state["started"])
    mhe.innovations = [row.copy() for row in innov]
    mhe.statuses = [str(s) for s in state.get("statuses", [])]
    mhe.iterations = [int(i) for i in state.get("iterations", [])]
    mhe.solve_times = [float(t) for t in state.get("solve_times", [])]
    mhe.failed_solves = int(state.get("failed_solves", 0))
    mhe.skipped_updates = int(state.get("skipped_updates", 0))
    mhe._last = {}
    mhe._lin_end = {} if lin is None else (
        {"A": lin[0][-1].copy(), "C": lin[1][-1].copy()} if lin[0] else
        {"C": lin[1][-1].copy()})
