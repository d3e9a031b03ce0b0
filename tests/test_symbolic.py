"""The CasADi filter against the NumPy filter, filterpy and brute-force recursions."""

from __future__ import annotations

import math

import numpy as np
import pytest
from filterpy.kalman import KalmanFilter

from ikf.core import kalman
from ikf.estimation import symbolic
from ikf.core.errors import ModelError


def _call(fn, *args):
    out = [np.asarray(v, dtype=float) for v in fn(*args)]
    return [v.item() if v.size == 1 else v for v in out]


def test_random_walk_step_is_the_numpy_step(rng):
    f = symbolic.symbolic_filter("random-walk")
    for _ in range(50):
        err, p, z = rng.normal(0, 0.01), rng.uniform(1e-7, 1e-3), rng.normal(0, 0.02)
        r, q = rng.uniform(1e-6, 1e-2), rng.uniform(1e-9, 1e-6)
        want = kalman.step(err, p, z, r, q)
        got = _call(f.step, err, p, z, r, q, 0.0, 0.01, 1.0)
        # (x_post, P_post, gain, innovation, S, x_next, P_next) vs the NumPy tuple
        # (err_post, p_post, gain, innovation, S, observed, err_next, p_next)
        assert len(got) == 7 and len(want) == 8 and bool(want[5])
        for g, w in zip(got, [want[i] for i in (0, 1, 2, 3, 4, 6, 7)], strict=True):
            assert float(g) == pytest.approx(w, rel=1e-12, abs=1e-18)


def test_missed_observation_predicts_only():
    f = symbolic.symbolic_filter("random-walk")
    x_post, p_post, gain, _, _, x_next, p_next = _call(f.step, 0.003, 2e-5, math.nan, math.nan, 4e-8, 0.0, 0.01, 0.0)
    want = kalman.step(0.003, 2e-5, math.nan, math.nan, 4e-8)
    assert (float(x_post), float(p_post), float(gain)) == (want[0], want[1], 0.0)
    assert float(p_next) == pytest.approx(want[7], rel=1e-15)
    assert np.isfinite([x_next, p_next]).all()


def test_drift_step_matches_filterpy(rng):
    f = symbolic.symbolic_filter("drift")
    dt, q, qb = 0.01, 4e-8, 1e-8
    kf = KalmanFilter(dim_x=2, dim_z=1)
    kf.F = np.array([[1.0, dt], [0.0, 1.0]])
    kf.H = np.array([[1.0, 0.0]])
    kf.Q = np.diag([q, qb])
    x, P = np.array([0.002, 1e-4]), np.array([[2e-5, 1e-6], [1e-6, 3e-6]])
    kf.x, kf.P = x.copy(), P.copy()
    for _ in range(200):
        z, r = rng.normal(0, 0.01), rng.uniform(1e-6, 1e-3)
        kf.R = np.array([[r]])
        kf.update(np.array([z]))
        x_post, p_post, gain, _, _, x, P = _call(f.step, x, P, z, r, q, qb, dt, 1.0)
        np.testing.assert_allclose(x_post.ravel(), kf.x.ravel(), rtol=1e-10, atol=1e-16)
        np.testing.assert_allclose(p_post, kf.P, rtol=1e-9, atol=1e-20)
        np.testing.assert_allclose(gain.ravel(), kf.K.ravel(), rtol=1e-10)
        kf.predict()
        np.testing.assert_allclose(P, kf.P, rtol=1e-9, atol=1e-20)
        x = x.ravel()


@pytest.mark.parametrize("model", ["random-walk", "drift"])
def test_riccati_iterate_is_the_brute_force_recursion(model):
    theta = (1e-4, 4e-8, 1e-8, 0.01)
    n = symbolic.n_states(model)
    p = np.eye(n) * 1e-3
    got = symbolic.riccati_iterate(model, p, theta, 30)
    F = np.array([[1.0, theta[3]], [0, 1]])[:n, :n]
    H = np.eye(1, n)
    Qm = np.diag([theta[1], theta[2]])[:n, :n]
    for k in range(31):
        np.testing.assert_allclose(got[k], p, rtol=1e-12)
        s = (H @ p @ H.T).item() + theta[0]
        K = p @ H.T / s
        p = F @ (p - K @ H @ p) @ F.T + Qm


def test_rootfinder_agrees_with_the_closed_form():
    for r in (3e-6, 1e-4, 2e-3):
        closed = symbolic.solve_steady_state("random-walk", r, 4e-8)
        root = symbolic.solve_steady_state("random-walk", r, 4e-8, method="rootfinder")
        assert closed.method == "closed-form" and root.method == "rootfinder"
        np.testing.assert_allclose(root.p_prior, closed.p_prior, rtol=1e-12)
        np.testing.assert_allclose(root.gain, closed.gain, rtol=1e-12)
        # AD through the root finder (implicit function theorem) against AD of the closed form
        np.testing.assert_allclose(root.dgain[:, :2], closed.dgain[:, :2], rtol=1e-8)


def test_unknown_model_and_method():
    with pytest.raises(ModelError, match="unknown error model 'ballistic'"):
        symbolic.symbolic_filter("ballistic")
    with pytest.raises(ModelError, match="no closed form"):
        symbolic.steady_state_functions("drift", "closed-form")
