"""Evaluation of a CasADi Function into preallocated NumPy arrays.

:class:`Buffered` is one buffer (one caller at a time); :class:`PerThread` gives each
thread its own, for Functions that models share (a ``DAEModel``'s outputs, its
consistent initialization), so that a sweep's threads do not overwrite each other's
arguments.

``Function.buffer()`` binds the Function's inputs and outputs to fixed memory: a call
copies the arguments into it, runs the Function and reads the outputs, without the
``DM`` objects of an ordinary call and their conversion (``np.asarray(DM)``: 1.1 ms for
the 297 x 64 ``dK`` of ``linearize`` at p = 8, m = 8; 1.7 ms of a 22 ms call over all
its outputs, measured on the stress study's (8, 8, 10 s) point). On small Functions the
ordinary call's conversions are most of the time: the P2D cell's outputs (474
instructions) take 70 us by an ordinary call with NumPy arguments and 3.7 us buffered.
"""

from __future__ import annotations

import threading
from typing import Any

import casadi as ca
import numpy as np


class Buffered:
    """``fn`` called with NumPy arguments, returning NumPy arrays (copies, dense, the
    shapes of ``fn``'s outputs); the values are those of ``fn(*args)`` (same machine
    code: the Function's own evaluation).

    Every input must be dense (a symbol of the SQP's Functions); a sparse output is
    scattered into a dense array (its structural zeros 0). One buffer per instance: not
    for concurrent calls from several threads (a controller is not shared that way).
    Unlike an ordinary call, most failures inside ``fn`` do not raise (CasADi's buffer
    returns what was computed, e.g. a rootfinder with ``error_on_fail`` False; one with
    it True raises ``RuntimeError`` as an ordinary call does): the caller checks the
    values (the SQP checks every interval's Newton residual and the finiteness of its
    outputs; ``DAEModel.consistent_algebraic`` its residual).

    Arguments as an ordinary call takes them: a number for any input (every entry set
    to it); for a vector input (one row or one column) any array of its length; for a
    matrix input an array of its exact shape. Anything else is a ``ValueError`` naming
    the input and both shapes.
    """

    def __init__(self, fn: ca.Function) -> None:
        self.fn = fn
        for i in range(fn.n_in()):
            if not fn.sparsity_in(i).is_dense():
                raise ValueError(f"{fn.name()}: input {fn.name_in(i)} is sparse; Buffered "
                                 "needs dense inputs")
        self._buf, self._eval = fn.buffer()
        self._args = [np.zeros(fn.nnz_in(i)) for i in range(fn.n_in())]
        self._res = [np.zeros(fn.nnz_out(i)) for i in range(fn.n_out())]
        for i, a in enumerate(self._args):
            self._buf.set_arg(i, memoryview(a))
        for i, r in enumerate(self._res):
            self._buf.set_res(i, memoryview(r))
        self._shape = [fn.size_out(i) for i in range(fn.n_out())]
        self._scatter: list[Any] = []
        for i in range(fn.n_out()):
            sp = fn.sparsity_out(i)
            if sp.is_dense():
                self._scatter.append(None)
            else:
                rows, cols = sp.get_triplet()
                self._scatter.append((np.asarray(rows, dtype=int), np.asarray(cols, dtype=int)))
        self.names = fn.name_out()
        self._size_in = [fn.size_in(i) for i in range(fn.n_in())]

    def __call__(self, *args: Any) -> list[np.ndarray]:
        if len(args) != len(self._args):
            raise TypeError(f"{self.fn.name()} takes {len(self._args)} arguments, "
                            f"got {len(args)}")
        for i, (a, v) in enumerate(zip(self._args, args, strict=True)):
            v = np.asarray(v, dtype=float)
            shape = self._size_in[i]
            if v.size == 1:  # a number: every entry (CasADi broadcasts a scalar)
                a[:] = v.reshape(())
            elif v.size == a.size and (min(shape) <= 1 or v.shape == shape):
                a[:] = v.ravel(order="F")
            else:
                raise ValueError(f"{self.fn.name()}: input {self.fn.name_in(i)} needs "
                                 f"shape {shape}, got shape {v.shape}")
        self._eval()
        out = []
        for r, shape, sc in zip(self._res, self._shape, self._scatter, strict=True):
            if sc is None:
                out.append(r.reshape(shape, order="F").copy())
            else:
                M = np.zeros(shape)
                M[sc[0], sc[1]] = r
                out.append(M)
        return out

    def named(self, *args: Any) -> dict[str, np.ndarray]:
        """The outputs by name."""
        return dict(zip(self.names, self(*args), strict=True))

    def dm(self, name: str) -> ca.DM:
        """Output ``name`` of the last call as a ``DM`` with the output's sparsity (for
        a sparse argument of another Function: no dense-to-sparse projection there)."""
        i = self.names.index(name)
        return ca.DM(self.fn.sparsity_out(i), self._res[i])


class PerThread:
    """``fn`` evaluated through a :class:`Buffered` of the calling thread (created on
    its first call there): the same values as ``Buffered(fn)``, safe to share between
    threads. Pickled without its buffers (rebuilt where it is unpickled)."""

    def __init__(self, fn: ca.Function) -> None:
        self.fn = fn
        self._local = threading.local()

    def _buffered(self) -> Buffered:
        b = getattr(self._local, "b", None)
        if b is None:
            b = self._local.b = Buffered(self.fn)
        return b

    def __call__(self, *args: Any) -> list[np.ndarray]:
        return self._buffered()(*args)

    def named(self, *args: Any) -> dict[str, np.ndarray]:
        """The outputs by name."""
        return self._buffered().named(*args)

    def __getstate__(self) -> dict[str, Any]:
        return {"fn": self.fn}

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.fn = state["fn"]
        self._local = threading.local()
