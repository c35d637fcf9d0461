"""Compiled P2D simulation: IDAS with JIT-compiled functions from the disk cache, and
the Radau IIA stepper, against IDAS at tolerance 1e-10 on the same model."""

from __future__ import annotations

import dataclasses
import shutil

import numpy as np
import pytest

from lionmpc.codegen.integrators import function_cache
from lionmpc.codegen.radau import radau_step
from lionmpc.models.p2d import P2DCell, P2DDiscretization, simulate_cc
from lionmpc.models.p2d.simulate import DEFAULT_OPTIONS
from lionmpc.models.simulator import IntegratorOptions, Simulator

REF = IntegratorOptions(abstol=1e-10, reltol=1e-10, max_num_steps=200000)
needs_gcc = pytest.mark.skipif(shutil.which("gcc") is None, reason="no gcc on PATH")


@pytest.fixture(scope="module")
def cell() -> P2DCell:
    return P2DCell(discretization=P2DDiscretization(n_p=3, n_s=3, n_n=3, solid="full"))


@pytest.fixture(scope="module")
def mid_charge(cell):
    x, z = simulate_cc(cell, 63.0, 0.0, t_max=300.0).final_state
    return x, cell.dae.consistent_algebraic(x, [63.0], z)


def test_radau_plant_step_matches_tight_idas(cell, mid_charge):
    """One 30 s step at 3C from a mid-charge state (uncompiled: the stepper's accuracy
    does not depend on compilation, test_export checks C == Python)."""
    x, z = mid_charge
    x_ref, z_ref = Simulator(cell.dae, 30.0, REF).step(x, z, [63.0])
    v_ref = cell.dae.evaluate_outputs(x_ref, z_ref, [63.0])["V"]
    errors = {}
    for elements in (1, 2):
        xf, zf, res = radau_step(cell.dae, 30.0, elements, 3)(x, z, 63.0)
        xf, zf = np.asarray(xf).ravel(), np.asarray(zf).ravel()
        errors[elements] = abs(cell.dae.evaluate_outputs(xf, zf, [63.0])["V"] - v_ref)
        assert float(res) < 1e-9  # Newton converged on every element
    # measured 0.10 uV (1 element) and 0.006 uV (2 elements); bound 10x: far below the
    # IDAS default's 5 uV and the 0.2 mV spatial error
    assert errors[1] < 1e-6 and errors[2] < 1e-7
    assert errors[2] < errors[1]  # converges with the step


def test_jit_without_compiler_falls_back_to_same_results(cell, mid_charge, tmp_path):
    x, z = mid_charge
    bad = dataclasses.replace(DEFAULT_OPTIONS, jit=True, compiler=str(tmp_path / "no-cc"),
                              cache_dir=str(tmp_path))
    a = Simulator(cell.dae, 30.0, bad).step(x, z, [63.0])
    b = Simulator(cell.dae, 30.0, DEFAULT_OPTIONS).step(x, z, [63.0])
    assert np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1])
    cache = function_cache(str(tmp_path), str(tmp_path / "no-cc"))
    assert not cache.available and "no C compiler" in cache.messages[0]
    assert not list(tmp_path.glob("*.casadi"))


def test_integrator_options_refuse_bad_compiler_settings():
    with pytest.raises(ValueError, match="compiler"):
        IntegratorOptions(jit=True, compiler="")
    with pytest.raises(ValueError, match="cache_dir"):
        IntegratorOptions(cache_dir=3)


@needs_gcc
@pytest.mark.slow
def test_compiled_idas_charge_equals_uncompiled_and_tight_idas(cell, tmp_path):
    """Full 3C charge: compiled IDAS (a fresh cache: compiles) against the VM and
    IDAS 1e-10; a second build loads from the cache (no compilation)."""
    jit = dataclasses.replace(DEFAULT_OPTIONS, jit=True, cache_dir=str(tmp_path))
    fresh = P2DCell(discretization=cell.discretization)
    a = simulate_cc(fresh, 63.0, 0.0, v_max=4.2, dt_out=1.0, options=jit)
    cache = function_cache(str(tmp_path), "gcc")
    assert cache.compilations >= 1
    n_compiled = cache.compilations
    b = simulate_cc(cell, 63.0, 0.0, v_max=4.2, dt_out=1.0)
    ref = simulate_cc(cell, 63.0, 0.0, v_max=4.2, dt_out=1.0, options=REF)
    assert a.reason == b.reason == "v_max reached"
    n = min(len(a.t), len(b.t))
    # same IDAS, same tolerances, compiled arithmetic: steps identical up to round-off
    # (measured max 2e-12 V); 1e-9 V bound
    assert np.max(np.abs(a.V[:n] - b.V[:n])) < 1e-9
    assert abs(a.t[-1] - b.t[-1]) < 1e-6
    t = ref.t[ref.t <= a.t[-1]]
    dv = np.max(np.abs(np.interp(t, a.t, a.V) - np.interp(t, ref.t, ref.V)))
    # the default tolerance's error (measured 8.2 uV, as uncompiled), bound 20 uV
    assert dv < 2e-5
    again = P2DCell(discretization=cell.discretization)
    simulate_cc(again, 63.0, 0.0, v_max=4.2, dt_out=1.0, options=jit)
    assert cache.compilations == n_compiled and cache.hits >= 1


def test_protocol_with_jit_but_no_compiler_equals_uncompiled(cell, tmp_path):
    bad = dataclasses.replace(DEFAULT_OPTIONS, jit=True, compiler=str(tmp_path / "no-cc"),
                              cache_dir=str(tmp_path))
    a = simulate_cc(cell, 63.0, 0.0, t_max=120.0, options=bad)
    b = simulate_cc(cell, 63.0, 0.0, t_max=120.0)
    assert a.reason == b.reason and np.array_equal(a.V, b.V)
