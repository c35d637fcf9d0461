"""``Buffered``: a Function evaluated into NumPy arrays gives the ordinary call's values
(dense and sparse outputs, repeated calls with new arguments, returned arrays not
overwritten by the next call) and names a wrong argument."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

from lionmpc.numerics.buffered import Buffered


def _fn() -> ca.Function:
    x, A = ca.MX.sym("x", 3), ca.MX.sym("A", 2, 3)
    return ca.Function("f", [x, A], [ca.sin(x), A @ x, ca.diag(x), ca.MX(2, 4), (A.T @ A)[:, 1]],
                       ["x", "A"], ["s", "Ax", "D", "Z", "c"])


def test_same_values_as_the_call():
    f = _fn()
    b = Buffered(f)
    rng = np.random.default_rng(0)
    kept = None
    for _ in range(3):
        x, A = rng.normal(size=3), rng.normal(size=(2, 3))
        got = b.named(x, A)
        ref = {k: np.asarray(v) for k, v in zip(f.name_out(), f(x, A), strict=True)}
        assert set(got) == set(ref)
        for k in ref:
            assert got[k].shape == ref[k].shape
            np.testing.assert_array_equal(got[k], ref[k])
        if kept is None:
            kept, x_kept = got["s"], x
    np.testing.assert_array_equal(kept.ravel(), np.sin(x_kept))  # a copy, not the buffer
    D = b.dm("D")  # the last call's sparse output with its own sparsity
    assert D.sparsity() == f.sparsity_out("D")
    np.testing.assert_array_equal(np.asarray(D), np.diag(x))


def test_wrong_argument_named():
    b = Buffered(_fn())
    with pytest.raises(ValueError, match="input A"):
        b(np.zeros(3), np.zeros(5))
    with pytest.raises(TypeError, match="takes 2 arguments"):
        b(np.zeros(3))
    x = ca.MX.sym("x", ca.Sparsity.diag(3))
    with pytest.raises(ValueError, match="sparse"):
        Buffered(ca.Function("g", [x], [x * 2]))


def test_per_thread_buffers_do_not_mix_threads():
    """Eight threads evaluating one shared ``PerThread`` with different arguments each
    get their own values (one shared buffer would hand some thread another's
    arguments' result: with ``Buffered`` in its place this fails, 5 runs of 5)."""
    import threading

    from lionmpc.numerics.buffered import PerThread

    x = ca.SX.sym("x", 50)
    f = ca.Function("f", [x], [ca.cumsum(ca.sin(x)) * 2.0])
    shared = PerThread(f)
    errors: list[float] = []

    def work(seed: int) -> None:
        rng = np.random.default_rng(seed)
        for _ in range(200):
            v = rng.normal(size=50)
            got = shared(v)[0].ravel()
            errors.append(float(np.max(np.abs(got - 2.0 * np.cumsum(np.sin(v))))))

    import sys

    start = threading.Barrier(8)

    def run(seed: int) -> None:
        start.wait()
        work(seed)

    threads = [threading.Thread(target=run, args=(s,)) for s in range(8)]
    old = sys.getswitchinterval()
    sys.setswitchinterval(1e-6)  # switch threads between the copy-in and the evaluation
    try:
        for t in threads:
            t.start()
        for t in threads:
            t.join()
    finally:
        sys.setswitchinterval(old)
    assert len(errors) == 1600 and max(errors) < 1e-12


def test_per_thread_pickles_without_its_buffers():
    import pickle

    from lionmpc.numerics.buffered import PerThread

    x = ca.SX.sym("x", 3)
    p = PerThread(ca.Function("g", [x], [x * x], ["x"], ["y"]))
    p([1.0, 2.0, 3.0])  # a buffer exists in this thread now
    q = pickle.loads(pickle.dumps(p))
    assert np.allclose(q.named([1.0, 2.0, 4.0])["y"].ravel(), [1.0, 4.0, 16.0])


def test_model_helpers_equal_the_ordinary_calls():
    """``DAEModel.outputs_at``, ``residual`` and ``consistent_algebraic`` (buffered)
    give the values of ``output_function``, ``dae_function`` and the rootfinder called
    as usual, on the P2D paper cell at several states and currents; a failed Newton
    solve still raises ``ConsistencyError``."""
    from lionmpc.models.dae import ConsistencyError
    from lionmpc.models.p2d import P2DCell

    cell = P2DCell()
    dae = cell.dae
    for soc, i_app in ((10.0, 30.0), (50.0, 63.0), (90.0, -20.0)):
        x, z = cell.initial_state(soc)
        zc = dae.consistent_algebraic(x, [i_app], z)
        ref_z = np.asarray(dae._rootfinder_fast(z, np.r_[x, i_app])).ravel()
        assert np.max(np.abs(zc - ref_z)) < 1e-12
        y = dae.outputs_at(x, zc, i_app)
        assert np.array_equal(y, np.asarray(dae.output_function(x, zc, i_app)).ravel())
        g = dae.residual(x, z, [i_app])
        assert np.array_equal(g, np.asarray(dae.dae_function(x, z, i_app)[1]).ravel())
        prof = cell.profiles(x, zc, i_app)
        ref = cell._profile_function(x=x, z=zc, u=i_app)
        assert all(np.array_equal(prof[k], np.asarray(v).ravel()) for k, v in ref.items())
    with pytest.raises(ConsistencyError):
        dae.consistent_algebraic(x, [1e9], z)


def test_arguments_as_an_ordinary_call_takes_them():
    """A number broadcasts, a vector input takes any array of its length, a matrix
    input only its exact shape (a transposed or flattened one would be read in the
    wrong order): the ordinary call's rules, with the input named."""
    x, y = ca.MX.sym("x", 2, 3), ca.MX.sym("y", 3)
    f = ca.Function("f", [x, y], [x @ y], ["X", "y"], ["r"])
    b = Buffered(f)
    X, Y = np.arange(6.0).reshape(2, 3), np.array([1.0, 2.0, 3.0])
    for yv in (Y, Y[None, :], Y[:, None], 2.0):
        assert np.array_equal(b(X, yv)[0], np.asarray(f(X, yv)))
    for bad in (X.T, X.ravel()):
        with pytest.raises(ValueError, match=r"input X needs shape \(2, 3\)"):
            b(bad, Y)
