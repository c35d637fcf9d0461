"""The disk cache of compiled CasADi functions (lionmpc.codegen.cache)."""

from __future__ import annotations

import shutil

import casadi as ca
import numpy as np
import pytest

from lionmpc.codegen.cache import CACHE_ENV, FunctionCache, default_cache_dir

needs_gcc = pytest.mark.skipif(shutil.which("gcc") is None, reason="no gcc on PATH")


def _function() -> ca.Function:
    """A small nonlinear function with a dense-ish Jacobian (x in R^3, p in R^2)."""
    x, p = ca.SX.sym("x", 3), ca.SX.sym("p", 2)
    y = ca.vertcat(ca.exp(x[0] * p[0]) + ca.sin(x[1]) * x[2], ca.log(1 + x[2] ** 2) * p[1],
                   ca.tanh(x[0] - x[1]) / (2 + ca.cos(p[0])))
    return ca.Function("probe_fun", [x, p], [y], ["x", "p"], ["y"])


def _rel(a, b) -> float:
    a, b = np.asarray(a, float), np.asarray(b, float)
    return float(np.max(np.abs(a - b)) / max(np.max(np.abs(b)), 1e-300))


@needs_gcc
def test_second_call_hits_the_cache_without_compiling(tmp_path):
    f = _function()
    c1 = FunctionCache(tmp_path)
    c1.compile(f)
    lib, _ = c1.paths(f)
    assert (c1.compilations, c1.hits) == (1, 0)
    mtime = lib.stat().st_mtime_ns
    c2 = FunctionCache(tmp_path)  # a second "run": new object, same folder
    g = c2.compile(f)
    assert (c2.compilations, c2.hits) == (0, 1)
    assert lib.stat().st_mtime_ns == mtime  # the library was not rewritten
    assert "External" in g.class_name()


@needs_gcc
def test_compiled_equals_uncompiled_with_derivatives(tmp_path):
    f = _function()
    g = FunctionCache(tmp_path).compile(f)
    rng = np.random.default_rng(0)
    for _ in range(5):
        x, p = rng.uniform(-1, 1, 3), rng.uniform(-1, 1, 2)
        # same C arithmetic as the VM up to the compiler's operation order: 1e-12
        assert _rel(g(x, p), f(x, p)) < 1e-12
        Jf = f.jacobian()(x, p, f(x, p))
        Jg = g.jacobian()(x, p, g(x, p))
        for a, b in zip(Jg, Jf, strict=True):
            assert _rel(a, b) < 1e-12
        seeds = (rng.normal(size=3), rng.normal(size=2))
        assert _rel(g.forward(1)(x, p, g(x, p), *seeds), f.forward(1)(x, p, f(x, p), *seeds)
                    ) < 1e-12
        adj = rng.normal(size=3)
        for a, b in zip(g.reverse(1)(x, p, g(x, p), adj), f.reverse(1)(x, p, f(x, p), adj),
                        strict=True):
            assert _rel(a, b) < 1e-12
    # the derivatives come from the library, not from finite differences or the VM
    assert "External" in g.jacobian().class_name()


@needs_gcc
def test_corrupted_entry_is_detected_and_rebuilt(tmp_path):
    f = _function()
    c1 = FunctionCache(tmp_path)
    c1.compile(f)
    lib, _ = c1.paths(f)
    lib.write_bytes(lib.read_bytes()[:1000])  # truncated library
    c2 = FunctionCache(tmp_path)
    g = c2.compile(f)
    assert c2.compilations == 1 and c2.hits == 0
    assert any("corrupted" in m for m in c2.messages)
    assert _rel(g([0.1, 0.2, 0.3], [0.4, 0.5]), f([0.1, 0.2, 0.3], [0.4, 0.5])) < 1e-12


@needs_gcc
def test_missing_metadata_is_rebuilt(tmp_path):
    f = _function()
    c1 = FunctionCache(tmp_path)
    c1.compile(f)
    c1.paths(f)[1].unlink()
    c2 = FunctionCache(tmp_path)
    c2.compile(f)
    assert c2.compilations == 1


def test_bad_compiler_falls_back_uncompiled(tmp_path):
    f = _function()
    cache = FunctionCache(tmp_path, compiler=str(tmp_path / "no-such-cc"))
    assert not cache.available
    assert cache.messages and "no C compiler" in cache.messages[0]
    g = cache.compile(f)
    assert g is f and cache.compilations == 0


def test_broken_compiler_falls_back_uncompiled(tmp_path):
    fake = tmp_path / "fakecc"
    fake.write_text("#!/bin/sh\necho 'fake compiler fails' >&2\nexit 3\n")
    fake.chmod(0o755)
    cache = FunctionCache(tmp_path / "cache", compiler=str(fake))
    assert not cache.available and "does not work" in cache.messages[0]
    assert cache.compile(_function()) is not None


def test_cache_dir_from_environment(monkeypatch, tmp_path):
    monkeypatch.setenv(CACHE_ENV, str(tmp_path / "c"))
    assert default_cache_dir() == tmp_path / "c"
    monkeypatch.delenv(CACHE_ENV)
    assert default_cache_dir().parts[-2:] == (".cache", "lionmpc")


@needs_gcc
def test_key_depends_on_flags_and_function(tmp_path):
    f = _function()
    a = FunctionCache(tmp_path, flags=("-O2",))
    b = FunctionCache(tmp_path, flags=("-O1",))
    assert a.key(f, ()) != b.key(f, ())
    assert a.key(f, ()) != a.key(f, ("jacobian",))
    x = ca.SX.sym("x")
    assert a.key(ca.Function("probe_fun", [x], [x * 2]), ()) != a.key(
        ca.Function("probe_fun", [x], [x * 3]), ())


def test_arguments_checked():
    with pytest.raises(ValueError, match="compiler"):
        FunctionCache(compiler="")
    with pytest.raises(ValueError, match="flags"):
        FunctionCache(flags="-O2")
    with pytest.raises(TypeError, match=r"casadi\.Function"):
        FunctionCache(compiler="/nonexistent/cc").compile("f")


@needs_gcc
def test_function_without_codegen_is_a_clear_error(tmp_path):
    z, p = ca.SX.sym("z"), ca.SX.sym("p")
    rf = ca.rootfinder("rf", "newton", ca.Function("g", [z, p], [z ** 3 - p]))
    from lionmpc.codegen.cache import CompileError

    with pytest.raises(CompileError, match="cannot generate C code for Newton"):
        FunctionCache(tmp_path).compile(rf, ())


@needs_gcc
@pytest.mark.slow
def test_two_processes_compiling_at_once_leave_a_valid_entry(tmp_path):
    """Atomic writes: two processes build the same library concurrently; both get a
    working function and the entry in the cache is valid (checksum matches)."""
    import subprocess
    import sys

    code = ("import sys, casadi as ca\n"
            "from lionmpc.codegen.cache import FunctionCache\n"
            "x = ca.SX.sym('x', 3)\n"
            "f = ca.Function('race_fun', [x], [ca.sin(x) * ca.sumsqr(x)])\n"
            "c = FunctionCache(sys.argv[1])\n"
            "g = c.compile(f)\n"
            "print(float(g([1, 2, 3])[0]))\n")
    procs = [subprocess.Popen([sys.executable, "-c", code, str(tmp_path)],
                              stdout=subprocess.PIPE, text=True) for _ in range(2)]
    outs = [p.communicate(timeout=120)[0] for p in procs]
    assert all(p.returncode == 0 for p in procs)
    expected = float(np.sin(1.0) * 14.0)
    assert all(abs(float(o) - expected) < 1e-12 for o in outs)
    x = ca.SX.sym("x", 3)
    f = ca.Function("race_fun", [x], [ca.sin(x) * ca.sumsqr(x)])
    c = FunctionCache(tmp_path)
    c.compile(f)
    assert c.hits == 1 and c.compilations == 0  # the entry left behind is valid
    assert not list(tmp_path.glob(".*.tmp"))  # no temporary files left
