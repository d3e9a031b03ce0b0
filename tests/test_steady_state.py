"""Per-bin steady state against independent solvers: closed form, control.dlqe,
scipy's DARE, finite differences and brute-force iteration."""

from __future__ import annotations

import dataclasses
import math

import control
import numpy as np
import pytest
from scipy import linalg

from ikf.core.noise import bin_r, pooled_r
from ikf.estimation.steady_state import (check_error_model, default_q_bias, gain_table, model_matrices, steady_state,
                                     suboptimal_covariance, switching_transients)
from ikf.estimation.study import default_q
from ikf.core.errors import ModelError
from ikf.core.noise_table import NoiseTable
from ikf.core.scenarios import PaperScenario

DT = 0.01


@pytest.fixture(scope="module")
def q_default(sensor, table):
    from ikf.models.rig import RigParams

    return default_q(RigParams(sensor, table), PaperScenario())


@pytest.fixture(scope="module", params=["random-walk", "drift"])
def gains(request, sensor, table, q_default):
    return gain_table(sensor, table, q_default, model=request.param, dt_s=DT)


def _oracle_matrices(model, q, qb, dt):
    """F, H, Q_m of the documented error models, written out here (not the code's):

    random walk: e(k+1) = e(k) + w, var w = Q; z = e + v.
    drift: e(k+1) = e(k) + dt b(k) + w_e, b(k+1) = b(k) + w_b, var w_e = Q, var w_b = Q_b;
    z = e + v.
    """
    if model == "random-walk":
        return np.array([[1.0]]), np.array([[1.0]]), np.array([[q]])
    assert model == "drift"
    return np.array([[1.0, dt], [0.0, 1.0]]), np.array([[1.0, 0.0]]), np.array([[q, 0.0], [0.0, qb]])


def _matrices(gt):
    return _oracle_matrices(gt.model, gt.q, gt.q_bias, gt.dt)


@pytest.mark.parametrize("model", ["random-walk", "drift"])
def test_model_matrices_are_the_documented_models(model):
    for got, want in zip(model_matrices(model, 4e-8, 1e-8, 0.02), _oracle_matrices(model, 4e-8, 1e-8, 0.02)):
        assert got.dtype == float
        np.testing.assert_array_equal(got, want)


def test_every_bin_agrees_with_scipy_dare_and_dlqe(gains, sensor, table):
    F, H, Qm = _matrices(gains)
    r_bins = bin_r(sensor, table)
    for b, r in zip(gains.bins, r_bins):
        assert b.r == pytest.approx(r, rel=1e-15)
        # Filtering DARE = control DARE of the dual system (F^T, H^T)
        p_scipy = linalg.solve_discrete_are(F.T, H.T, Qm, np.array([[r]]))
        np.testing.assert_allclose(np.array(b.p_prior_matrix), p_scipy, rtol=1e-10, atol=0)
        # dlqe returns the predictor gain L = F P H^T / S (x_{k+1|k} = F x + L nu);
        # the filter (update) gain is K = F^{-1} L.
        L, p_dlqe, poles = control.dlqe(F, np.eye(F.shape[0]), H, Qm, np.array([[r]]))
        np.testing.assert_allclose(np.array(b.p_prior_matrix), p_dlqe, rtol=1e-10, atol=0)
        np.testing.assert_allclose(np.array(b.gain_vector), np.linalg.solve(F, L).ravel(), rtol=1e-10)
        # eig(F - L H) = eig(F (I - K H)) = eig((I - K H) F): the same poles
        np.testing.assert_allclose(sorted(np.abs(poles)), sorted(abs(p) for p in b.poles), rtol=1e-10)
        assert b.pole == pytest.approx(max(abs(p) for p in poles), rel=1e-10)
        # posterior, innovation variance from their definitions
        k = np.array(b.gain_vector).reshape(-1, 1)
        np.testing.assert_allclose(np.array(b.p_post_matrix), (np.eye(k.size) - k @ H) @ p_scipy, rtol=1e-9)
        assert b.innovation_variance == pytest.approx(p_scipy[0, 0] + r, rel=1e-12)


def test_scalar_bins_match_the_closed_form(sensor, table, q_default):
    gt = gain_table(sensor, table, q_default)
    for b in gt.bins:
        q, r = q_default, b.r
        p = (q + math.sqrt(q * q + 4 * q * r)) / 2
        k = p / (p + r)
        assert b.p_prior == pytest.approx(p, rel=1e-12)
        assert b.gain == pytest.approx(k, rel=1e-12)
        assert b.p_post == pytest.approx((1 - k) * p, rel=1e-12)
        assert b.pole == pytest.approx(1 - k, rel=1e-12)
        assert b.tau_steps == pytest.approx(-1 / math.log(1 - k), rel=1e-10)
        assert b.tau_s == pytest.approx(b.tau_steps * DT, rel=1e-12)
        assert b.noise_gain == pytest.approx(k / (2 - k), rel=1e-9)
        assert b.enbw_hz == pytest.approx(k / (2 - k) / (2 * DT), rel=1e-9)


def test_brute_force_riccati_iteration_converges_to_the_table(gains):
    F, H, Qm = _matrices(gains)
    for b in gains.bins[::3]:
        p = Qm.copy()
        for _ in range(20000):
            s = (H @ p @ H.T).item() + b.r
            p = F @ (p - p @ H.T @ H @ p / s) @ F.T + Qm
        np.testing.assert_allclose(np.array(b.p_prior_matrix), p, rtol=1e-8)


def test_settle_steps_by_brute_force(gains):
    """Run the noise-free error response of the slowest mode, x(k+1) = (I - K H) F x(k),
    step by step from that mode's eigenvector and count the steps until |x| stays
    within 1 % / 5 % of where it started."""
    F, H, _ = _matrices(gains)
    for b in gains.bins:
        k = np.array(b.gain_vector).reshape(-1, 1)
        A = (np.eye(k.size) - k @ H) @ F
        w, V = np.linalg.eig(A)
        x0 = V[:, np.argmax(np.abs(w))]  # complex for an oscillating pair
        x, ratio = x0.copy(), [1.0]
        while ratio[-1] > 1e-4:
            x = A @ x
            ratio.append(float(np.linalg.norm(x) / np.linalg.norm(x0)))
            assert len(ratio) < 100000
        for band, field in ((0.01, "settle_steps_1pct"), (0.05, "settle_steps_5pct")):
            last_outside = max(n for n, rho in enumerate(ratio) if rho > band)
            assert getattr(b, field) == last_outside + 1


def test_noise_bandwidth_by_impulse_response(gains):
    F, H, _ = _matrices(gains)
    for b in gains.bins[::4]:
        k = np.array(b.gain_vector).reshape(-1, 1)
        A = (np.eye(k.size) - k @ H) @ F
        h, x = [], k.copy()
        for _ in range(20000):
            h.append((H @ x).item())
            x = A @ x
        h = np.array(h)
        assert b.noise_gain == pytest.approx(np.sum(h ** 2), rel=1e-8)
        assert b.enbw_hz == pytest.approx(np.sum(h ** 2) / np.sum(h) ** 2 / (2 * DT), rel=1e-7)


def _dare_gain(model, r, q, qb, dt):
    F, H, Qm = _oracle_matrices(model, q, qb, dt)
    p = linalg.solve_discrete_are(F.T, H.T, Qm, np.array([[r]]))
    return p[0, 0], (p @ H.T / ((H @ p @ H.T).item() + r))[0, 0]


def test_sensitivities_match_central_differences_of_scipy(gains):
    for b in gains.bins[::3]:
        for name, index in (("r", 0), ("q", 1)):
            args = dict(r=b.r, q=gains.q)
            h = 1e-4 * args[name]
            hi = _dare_gain(gains.model, **{**args, name: args[name] + h}, qb=gains.q_bias, dt=gains.dt)
            lo = _dare_gain(gains.model, **{**args, name: args[name] - h}, qb=gains.q_bias, dt=gains.dt)
            dp, dk = (hi[0] - lo[0]) / (2 * h), (hi[1] - lo[1]) / (2 * h)
            assert getattr(b, f"dgain_d{name}") == pytest.approx(dk, rel=1e-5)
            assert getattr(b, f"dp_d{name}") == pytest.approx(dp, rel=1e-5)
        # a 10 % larger std: first-order figure against the exact change
        exact = _dare_gain(gains.model, b.r * 1.1 ** 2, gains.q, gains.q_bias, gains.dt)[1] - b.gain
        assert b.dgain_std10 == pytest.approx(exact, rel=0.15)
        assert b.dgain_std10_rel == pytest.approx(b.dgain_std10 / b.gain, rel=1e-12)


def test_conventional_columns(gains, sensor, table):
    r_conv = pooled_r(sensor, table)
    assert gains.r_conventional == pytest.approx(r_conv, rel=1e-15)
    _, k_conv = _dare_gain(gains.model, r_conv, gains.q, gains.q_bias, gains.dt)
    F, H, Qm = _matrices(gains)
    for b in gains.bins:
        assert b.gain_conventional == pytest.approx(k_conv, rel=1e-10)
        assert b.gain_conventional_error == pytest.approx(k_conv / b.gain - 1, rel=1e-8, abs=1e-12)
        assert b.nees_conventional == pytest.approx(b.p_post_conventional_actual / b.p_post_conventional, rel=1e-12)
    # the over-confidence the paper describes: where the bin is noisier than the pooled R
    noisy = [b for b in gains.bins if b.r > r_conv]
    assert noisy and all(b.gain_conventional > b.gain and b.nees_conventional > 1 for b in noisy)


def test_suboptimal_covariance_by_brute_force(gains):
    F, H, Qm = _matrices(gains)
    b = gains.bins[0]
    k = np.array(gains.bins[-1].gain_vector).reshape(-1, 1)  # the wrong gain for bin 0
    x_prior, x_post = suboptimal_covariance(F, H, Qm, k, b.r)
    x = np.zeros_like(Qm)
    ikh = np.eye(k.size) - k @ H
    for _ in range(50000):
        post = ikh @ x @ ikh.T + k @ k.T * b.r
        x = F @ post @ F.T + Qm
    np.testing.assert_allclose(x_prior, x, rtol=1e-8)
    np.testing.assert_allclose(x_post, post, rtol=1e-8)
    # with the bin's own gain the actual covariance is the filter's own
    _, own = suboptimal_covariance(F, H, Qm, np.array(b.gain_vector), b.r)
    np.testing.assert_allclose(own, np.array(b.p_post_matrix), rtol=1e-9)


def _brute_switch(gt, i, j, band=0.01, steps=3000):
    F, H, Qm = _matrices(gt)
    target = np.array(gt.bins[j].p_prior_matrix)
    w, v = np.linalg.eigh(target)
    m = v @ np.diag(w ** -0.5) @ v.T
    p = np.array(gt.bins[i].p_prior_matrix)
    outside = []
    for k in range(steps):
        outside.append(np.linalg.norm(m @ p @ m - np.eye(len(w)), 2) > band)
        s = (H @ p @ H.T).item() + gt.bins[j].r
        p = F @ (p - p @ H.T @ H @ p / s) @ F.T + Qm
    return max((k + 1 for k, o in enumerate(outside) if o), default=0)


def test_switching_transients_by_brute_force(gains):
    matrix = switching_transients(gains)
    n = gains.n_bins
    assert matrix.shape == (n, n) and matrix.dtype.kind == "i"
    assert np.all(np.diag(matrix) == 0)
    for i, j in ((0, 9), (9, 0), (2, 5), (5, 4)):
        assert matrix[i, j] == _brute_switch(gains, i, j)


def test_gain_table_is_immutable_and_serialises(gains):
    with pytest.raises(dataclasses.FrozenInstanceError):
        gains.q = 1.0
    assert isinstance(gains.bins, tuple)
    with pytest.raises(AttributeError):
        gains.bins[0].gain = 0.5
    doc = gains.to_json()
    assert doc["model"] == gains.model and doc["q"] == gains.q and doc["dt"] == gains.dt
    for key in ("v_low", "v_high", "sigma_v", "r", "p_prior", "p_post", "gain", "pole", "tau_steps",
                "settle_steps_1pct", "dgain_dr", "dgain_dq"):
        assert all(key in b for b in doc["bins"])
    import json

    json.dumps(doc)  # plain types only


# -- bad input ----------------------------------------------------------------------
@pytest.mark.parametrize("q", [0.0, -1e-8, math.nan, math.inf])
def test_bad_q(sensor, table, q):
    with pytest.raises(ModelError, match="Q must be finite and > 0 m\\^2"):
        gain_table(sensor, table, q)


@pytest.mark.parametrize("r", [0.0, -1e-4, math.nan])
def test_bad_r(r):
    with pytest.raises(ModelError, match="R must be finite and > 0 m\\^2"):
        steady_state(r, 4e-8)
    with pytest.raises(ModelError, match="conventional filter's R must be finite and > 0"):
        from ikf.models.defaults import default_noise_table, default_sensor

        gain_table(default_sensor(), default_noise_table(), 4e-8, r_conventional_m2=r)


def test_empty_bin(sensor, table):
    count = table.count.copy()
    count[3] = 0
    holed = NoiseTable(table.edges_v, table.mean_v, table.std_v, count)
    with pytest.raises(ModelError, match="bin 3 \\(1.124-1.312 V\\) of the noise table has no samples"):
        gain_table(sensor, holed, 4e-8)


def test_drift_without_bias_noise_is_not_stabilisable(sensor, table):
    with pytest.raises(ModelError, match="not stabilisable: its mode b .* driven by no process noise"):
        gain_table(sensor, table, 4e-8, model="drift", q_bias=0.0)


@pytest.mark.parametrize("model", ["random-walk", "drift"])
@pytest.mark.parametrize("dt", [0.0, -0.01, math.nan, math.inf])
def test_bad_dt_is_named_before_the_model_checks(sensor, table, model, dt):
    # dt = 0 also makes the drift model undetectable (b never reaches e); the message
    # names dt, the one message for every bad dt.
    with pytest.raises(ModelError, match=f"^dt must be finite and > 0 s, got {dt!r}$"):
        gain_table(sensor, table, 4e-8, model=model, dt_s=dt)
    with pytest.raises(ModelError, match="^dt must be finite and > 0 s"):
        steady_state(1e-4, 4e-8, model=model, dt_s=dt)


def test_pbh_checks_on_general_models():
    # measuring only the bias leaves the position error's integrator unseen
    with pytest.raises(ModelError, match="undetectable"):
        check_error_model([[1, 0.01], [0, 1]], [[0, 1]], np.diag([1e-8, 1e-8]), names=["e", "b"])
    # an unstable mode that the measurement does not see
    with pytest.raises(ModelError, match="undetectable: its mode x1 \\(eigenvalue 1.5\\)"):
        check_error_model(np.diag([1.0, 1.5]), [[1, 0]], np.eye(2))
    # a stable unseen mode is fine (detectable)
    check_error_model(np.diag([1.0, 0.5]), [[1, 0]], np.eye(2))
    with pytest.raises(ModelError, match="positive semi-definite"):
        check_error_model(np.eye(1), np.eye(1), [[-1.0]])


def test_bad_q_bias_and_model(sensor, table):
    with pytest.raises(ModelError, match="Q_b \\(the bias random-walk variance\\) must be finite and >= 0 "
                                         "\\(m/s\\)\\^2, got -1.0"):
        gain_table(sensor, table, 4e-8, model="drift", q_bias=-1.0)
    with pytest.raises(ModelError, match="unknown error model 'ballistic'; choose one of random-walk, drift"):
        gain_table(sensor, table, 4e-8, model="ballistic")
    with pytest.raises(ModelError, match="unknown error model 'ballistic'"):
        steady_state(1e-4, 4e-8, model="ballistic")
    with pytest.raises(ModelError, match="unknown error model 'ballistic'"):
        model_matrices("ballistic", 4e-8, 1e-8, 0.01)
    with pytest.raises(ModelError, match="Q must have 0 dimension"):
        gain_table(sensor, table, [4e-8, 5e-8])


def test_default_q_bias_scales_with_dt(sensor, table):
    gt = gain_table(sensor, table, 4e-8, model="drift", dt_s=0.02)
    assert gt.q_bias == default_q_bias(0.02) == pytest.approx(2e-8)
