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


@pytest.mark.parametrize("model", ["random-walk", "drift"])
def test_cycle_partials_against_their_closed_forms(model, rng):
    """CasADi's partial derivatives of one covariance cycle at an arbitrary P against the
    textbook ones: d vec R / d vec P = A (x) A with A = F (I - K H) (what lets the steady
    state's implicit-function derivative be a discrete Lyapunov solve), dR/dr = F K K^T F^T,
    dR/dq = e1 e1^T, dR/dq_b = e2 e2^T, and dR/ddt from F' = [[0, 1], [0, 0]]."""
    n = symbolic.n_states(model)
    r, q, qb, dt = 1e-4, 4e-8, 1e-8, 0.01
    L = rng.normal(size=(n, n)) * 1e-3
    P = L @ L.T + np.eye(n) * 1e-6
    cp = symbolic.cycle_partials(model, P, (r, q, qb, dt))
    F = np.array([[1.0, dt], [0.0, 1.0]])[:n, :n]
    H = np.eye(1, n)
    s = (H @ P @ H.T).item() + r
    K = P @ H.T / s
    A = F @ (np.eye(n) - K @ H)
    post = P - K @ H @ P
    np.testing.assert_allclose(cp.gain, K.ravel(), rtol=1e-13)
    np.testing.assert_allclose(cp.p_post, post, rtol=1e-12, atol=1e-20)
    assert cp.innovation_variance == pytest.approx(s, rel=1e-15)
    np.testing.assert_allclose(cp.dcycle_dp, np.kron(A, A), rtol=1e-12, atol=1e-15)
    unvec = [cp.dcycle_dtheta[:, i].reshape(n, n, order="F") for i in range(4)]
    np.testing.assert_allclose(unvec[0], F @ K @ K.T @ F.T, rtol=1e-12)
    np.testing.assert_allclose(unvec[1], np.eye(n)[:, :1] @ np.eye(n)[:1], atol=1e-15)
    if n == 2:
        np.testing.assert_allclose(unvec[2], np.diag([0.0, 1.0]), atol=1e-15)
        dF = np.array([[0.0, 1.0], [0.0, 0.0]])
        np.testing.assert_allclose(unvec[3], dF @ post @ F.T + F @ post @ dF.T, rtol=1e-12)
    else:
        np.testing.assert_array_equal(unvec[2], 0.0)
        np.testing.assert_array_equal(unvec[3], 0.0)
    # the gain's partials: dK/dr = -K / S, and along a direction X of P
    np.testing.assert_allclose(cp.dgain_dtheta[:, 0], -K.ravel() / s, rtol=1e-12)
    X = rng.normal(size=(n, n))
    X = X + X.T
    want = (X @ H.T - K * (H @ X @ H.T).item()) / s
    np.testing.assert_allclose(cp.dgain_dp @ X.reshape(-1, order="F"), want.ravel(), rtol=1e-10, atol=1e-15)


def test_unknown_model():
    with pytest.raises(ModelError, match="unknown error model 'ballistic'"):
        symbolic.symbolic_filter("ballistic")
    with pytest.raises(ModelError, match="unknown error model 'ballistic'"):
        symbolic.cycle_partials("ballistic", np.eye(1), (1e-4, 4e-8, 0.0, 0.01))


def test_symbolic_does_not_import_the_steady_state():
    """The model statement is a leaf both import; symbolic never imports steady_state."""
    import subprocess
    import sys

    code = ("import sys, ikf.estimation.symbolic; "
            "print('ikf.estimation.steady_state' in sys.modules, 'ikf.estimation.model' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split()
    assert out == ["False", "True"]
