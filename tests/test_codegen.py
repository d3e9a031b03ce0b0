"""CasADi's generated C filter step, compiled with the system compiler, against the Python filter."""

from __future__ import annotations

import ctypes
import shutil
import subprocess

import numpy as np
import pytest
from filterpy.kalman import KalmanFilter

from ikf.estimation.study import StudyConfig, run_study
from ikf.estimation.symbolic import generate_c

CC = shutil.which("cc") or shutil.which("gcc")
pytestmark = pytest.mark.skipif(CC is None, reason="no C compiler on this system")
D = ctypes.POINTER(ctypes.c_double)


def _build(tmp_path, model):
    gen = generate_c(tmp_path, model)
    lib = tmp_path / f"lib{gen.step_name}.so"
    subprocess.run([CC, "-shared", "-fPIC", "-O2", "-std=c99", str(gen.step_source), str(gen.pass_source),
                    "-o", str(lib), "-lm"], check=True, capture_output=True, text=True)
    so = ctypes.CDLL(str(lib))
    fn = getattr(so, gen.pass_name)
    fn.restype = ctypes.c_int
    fn.argtypes = [ctypes.c_longlong, D, D, D, ctypes.c_double, ctypes.c_double, D, D, D, D, D]
    return gen, fn


def _run_c(fn, n, z, r, q, q_bias, dt, x0, p0):
    T = z.size
    arrays = [np.ascontiguousarray(a, dtype=float) for a in (z, r, np.broadcast_to(q, z.shape), x0, p0)]
    x_post, p_post, gain = np.empty((T, n)), np.empty((T, n, n)), np.empty((T, n))
    ptr = lambda a: a.ctypes.data_as(D)  # noqa: E731
    status = fn(T, ptr(arrays[0]), ptr(arrays[1]), ptr(arrays[2]), q_bias, dt, ptr(arrays[3]), ptr(arrays[4]),
                ptr(x_post), ptr(p_post), ptr(gain))
    assert status == 0
    return x_post, p_post, gain


@pytest.fixture(scope="module")
def study(rig):
    return run_study(StudyConfig(rig, runs=3, seed=7))


def test_generated_random_walk_pass_matches_filter_pass(tmp_path, study):
    gen, fn = _build(tmp_path, "random-walk")
    assert gen.step_header.exists() and gen.n == 1
    checked = 0
    for name in ("conventional", "proposed"):
        res = study.estimates[name].result  # the Python filter (ikf.estimation.filtering.filter_pass)
        for b in range(res.z.shape[1]):
            # the readings the screening let through (the generated pass has no screening)
            z, r, q = np.where(res.observed[:, b], res.z[:, b], np.nan), res.r[:, b], res.q[:, b]
            assert not res.p_added[:, b].any()
            x_post, p_post, gain = _run_c(fn, 1, z, r, q, 0.0, 0.01, [res.err0[b]], [res.p0[b]])
            np.testing.assert_allclose(x_post[:, 0], res.err_post[:, b], rtol=1e-12, atol=1e-15)
            np.testing.assert_allclose(p_post[:, 0, 0], res.p_post[:, b], rtol=1e-12, atol=0)
            np.testing.assert_allclose(gain[:, 0], res.gain[:, b], rtol=1e-12, atol=0)
            checked += z.size
    assert checked == 6 * study.log.n_steps


def test_generated_pass_handles_missed_readings(tmp_path, rng):
    from ikf.estimation.filtering import filter_pass

    _, fn = _build(tmp_path, "random-walk")
    T = 400
    z = rng.normal(0, 0.01, T)
    r = rng.uniform(1e-6, 1e-3, T)
    z[rng.random(T) < 0.2] = np.nan
    r[50:60] = np.nan
    res = filter_pass(z, r, 4e-8, 0.001, 1e-4, compiled=False)
    x_post, p_post, gain = _run_c(fn, 1, z, r, np.full(T, 4e-8), 0.0, 0.01, [0.001], [1e-4])
    np.testing.assert_allclose(x_post[:, 0], res.err_post, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(p_post[:, 0, 0], res.p_post, rtol=1e-12)
    np.testing.assert_array_equal(gain[:, 0] == 0, ~res.observed)


def test_generated_drift_pass_matches_filterpy(tmp_path, study):
    _, fn = _build(tmp_path, "drift")
    res = study.estimates["proposed"].result
    z, r = res.z[:, 0], res.r[:, 0]
    dt, q, qb = 0.01, float(study.q_m2), 1e-8
    x0, p0 = np.zeros(2), np.diag([res.p0[0], 1e-6])
    x_post, p_post, gain = _run_c(fn, 2, z, r, np.full(z.size, q), qb, dt, x0, p0)
    kf = KalmanFilter(dim_x=2, dim_z=1)
    kf.F, kf.H, kf.Q = np.array([[1.0, dt], [0.0, 1.0]]), np.array([[1.0, 0.0]]), np.diag([q, qb])
    kf.x, kf.P = x0.copy(), p0.copy()
    for k in range(z.size):
        if np.isfinite(z[k]) and np.isfinite(r[k]):
            kf.update(np.array([z[k]]), R=np.array([[r[k]]]))
        np.testing.assert_allclose(x_post[k], kf.x.ravel(), rtol=1e-9, atol=1e-14)
        np.testing.assert_allclose(p_post[k], kf.P, rtol=1e-9, atol=1e-20)
        kf.predict()
