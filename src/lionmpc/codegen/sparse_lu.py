"""Sparse LU factorization with a static pivot order, as CasADi SX expressions.

A Newton matrix whose sparsity is fixed (e.g. ``gamma / h * M - J`` of a DAE) can be
factorized by Gaussian elimination in an order chosen once, at build time, from a
numeric LU with partial pivoting (SuperLU, :func:`scipy.sparse.linalg.splu`) at a
representative point. The elimination is then straight-line code: SX expressions
(one multiplication or subtraction per flop, no index arithmetic, no allocation) that
``CodeGenerator`` writes as C. Against CasADi's symbolic sparse QR (``qr_sparse``) of
the P2D Newton matrices it needs 5-10x fewer operations (docs/codegen.md).

The price of a static order is that pivots are not checked at run time: a pivot that
became tiny shows as a large residual after the Newton iterations that use the
factors, and the caller (:class:`~lionmpc.codegen.stepper.CompiledSimulator`) rejects
the step on that residual.

Complex matrices (the ``(alpha + i beta) / h * M - J`` block of Radau IIA) are handled
as pairs ``(re, im)`` of SX with structurally zero imaginary parts skipped.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spl

#: An entry: real part, imaginary part (None: structurally zero).
Entry = tuple[ca.SX, ca.SX | None]


def pivot_order(A: np.ndarray | sp.spmatrix) -> tuple[np.ndarray, np.ndarray]:
    """``(rows, cols)``: the pivot order of SuperLU's LU of the numeric matrix ``A``
    (COLAMD column order, partial pivoting): step k eliminates ``A[rows[k], cols[k]]``."""
    lu = spl.splu(sp.csc_matrix(A), permc_spec="COLAMD")
    n = len(lu.perm_r)
    rows, cols = np.empty(n, dtype=int), np.empty(n, dtype=int)
    rows[lu.perm_r] = np.arange(n)  # Pr A Pc = L U: row i of A is pivot row perm_r[i]
    cols[lu.perm_c] = np.arange(n)  # and column i of A pivot column perm_c[i]
    return rows, cols


def _mul(a: Entry, b: Entry) -> Entry:
    ar, ai = a
    br, bi = b
    if ai is None and bi is None:
        return ar * br, None
    if ai is None:
        return ar * br, ar * bi
    if bi is None:
        return ar * br, ai * br
    return ar * br - ai * bi, ar * bi + ai * br


def _sub(a: Entry, b: Entry) -> Entry:
    ar, ai = a
    br, bi = b
    if ai is None and bi is None:
        return ar - br, None
    return ar - br, (ai if ai is not None else 0) - (bi if bi is not None else 0)


def _inv(a: Entry) -> Entry:
    ar, ai = a
    if ai is None:
        return 1.0 / ar, None
    den = 1.0 / (ar * ar + ai * ai)
    return ar * den, -ai * den


@dataclass
class StaticLU:
    """The factors of ``A[rows][:, cols] = L U`` (L unit lower, U upper, both as SX
    entries keyed by position in the pivot order) and the inverse pivots.

    Build with :func:`factorize`; :meth:`solve` gives ``A^{-1} b``.
    """

    n: int
    rows: np.ndarray
    cols: np.ndarray
    lower: list[list[tuple[int, Entry]]]  # lower[i]: (k < i, L[i, k])
    upper: list[list[tuple[int, Entry]]]  # upper[k]: (j > k, U[k, j])
    inv_pivot: list[Entry]
    complex: bool

    @property
    def nnz(self) -> int:
        """Entries of L (strictly lower) and U (with the diagonal)."""
        return sum(map(len, self.lower)) + sum(map(len, self.upper)) + self.n

    def solve(self, b: Entry | ca.SX) -> Entry | ca.SX:
        """``A^{-1} b`` for a dense column ``b`` (SX; a pair ``(re, im)`` for a
        complex factorization, ``im`` may be None)."""
        if self.complex:
            br, bi = b
            y: list[Entry] = [(br[int(r)], None if bi is None else bi[int(r)])
                              for r in self.rows]
        else:
            y = [(b[int(r)], None) for r in self.rows]
        for i in range(self.n):  # forward: L y = P b
            for k, lik in self.lower[i]:
                y[i] = _sub(y[i], _mul(lik, y[k]))
        for k in range(self.n - 1, -1, -1):  # backward: U w = y
            for j, ukj in self.upper[k]:
                y[k] = _sub(y[k], _mul(ukj, y[j]))
            y[k] = _mul(self.inv_pivot[k], y[k])
        out_r: list[ca.SX] = [ca.SX(0)] * self.n
        out_i: list[ca.SX] = [ca.SX(0)] * self.n
        for k, c in enumerate(self.cols):
            out_r[int(c)] = y[k][0]
            out_i[int(c)] = y[k][1] if y[k][1] is not None else ca.SX(0)
        if self.complex:
            return ca.vertcat(*out_r), ca.vertcat(*out_i)
        return ca.vertcat(*out_r)


def factorize(A_re: ca.SX, A_im: ca.SX | None, rows: np.ndarray, cols: np.ndarray
              ) -> StaticLU:
    """Gaussian elimination of the sparse SX matrix ``A_re + i A_im`` (``A_im`` None:
    real; its nonzeros must lie in ``A_re``'s pattern) in the pivot order
    ``(rows, cols)`` (e.g. from :func:`pivot_order`), right-looking, with fill-in
    followed structurally. Returns the :class:`StaticLU`."""
    n = A_re.size1()
    if A_re.size2() != n or len(rows) != n or len(cols) != n:
        raise ValueError(f"A must be square and rows/cols of length {n}")
    prow = np.empty(n, dtype=int)
    prow[np.asarray(rows)] = np.arange(n)
    pcol = np.empty(n, dtype=int)
    pcol[np.asarray(cols)] = np.arange(n)
    # working matrix in pivot positions: a[i] = {j: entry}
    a: list[dict[int, Entry]] = [{} for _ in range(n)]
    spA = A_re.sparsity()
    r_idx, c_idx = spA.get_triplet()
    im_map: dict[tuple[int, int], ca.SX] = {}
    if A_im is not None:
        ri, ci = A_im.sparsity().get_triplet()
        for r, c in zip(ri, ci, strict=True):
            im_map[(r, c)] = A_im[r, c]
    for r, c in zip(r_idx, c_idx, strict=True):
        a[prow[r]][pcol[c]] = (A_re[r, c], im_map.pop((r, c), None))
    if im_map:
        raise ValueError("A_im has nonzeros outside the pattern of A_re")
    colrows: list[set[int]] = [set() for _ in range(n)]  # rows i > j with a[i][j] != 0
    for i in range(n):
        for j in a[i]:
            if i > j:
                colrows[j].add(i)
    lower: list[list[tuple[int, Entry]]] = [[] for _ in range(n)]
    upper: list[list[tuple[int, Entry]]] = [[] for _ in range(n)]
    inv_pivot: list[Entry] = []
    for k in range(n):
        if k not in a[k]:
            raise ValueError(f"structurally zero pivot at step {k}: the pivot order does "
                             "not fit the sparsity")
        inv = _inv(a[k][k])
        inv_pivot.append(inv)
        urow = [(j, v) for j, v in a[k].items() if j > k]
        upper[k] = urow
        for i in sorted(colrows[k]):
            lik = _mul(a[i].pop(k), inv)
            lower[i].append((k, lik))
            row = a[i]
            for j, ukj in urow:
                prod = _mul(lik, ukj)
                if j in row:
                    row[j] = _sub(row[j], prod)
                else:
                    row[j] = (-prod[0], None if prod[1] is None else -prod[1])
                    if i > j:
                        colrows[j].add(i)
        a[k] = {}
    return StaticLU(n, np.asarray(rows), np.asarray(cols), lower, upper, inv_pivot,
                    A_im is not None)


def entries(lus: list[StaticLU]) -> list[Any]:
    """The SX entries of the factors (real parts, and imaginary where present), in the
    order :func:`with_entries` reads them."""
    out: list[Any] = []

    def add(e: Any) -> None:
        out.append(e[0])
        if e[1] is not None:
            out.append(e[1])

    for lu in lus:
        for row in lu.lower:
            for _k, e in row:
                add(e)
        for row in lu.upper:
            for _j, e in row:
                add(e)
        for e in lu.inv_pivot:
            add(e)
    return out


def with_entries(lus: list[StaticLU], vec: Any) -> list[StaticLU]:
    """Copies of ``lus`` whose entries are the elements of ``vec`` (the order of
    :func:`entries`)."""
    pos = 0

    def take(e: Any) -> Any:
        nonlocal pos
        re = vec[pos]
        pos += 1
        im = None
        if e[1] is not None:
            im = vec[pos]
            pos += 1
        return (re, im)

    out = []
    for lu in lus:
        lower = [[(k, take(e)) for k, e in row] for row in lu.lower]
        upper = [[(j, take(e)) for j, e in row] for row in lu.upper]
        inv = [take(e) for e in lu.inv_pivot]
        out.append(dataclasses.replace(lu, lower=lower, upper=upper, inv_pivot=inv))
    return out
