"""Per-bin steady state against independent solvers: closed form, control.dlqe,
scipy's DARE, finite differences and brute-force iteration; parameters out of range."""

from __future__ import annotations

import dataclasses
import math

import control
import numpy as np
import pytest
from scipy import linalg

from ikf.core.noise import bin_r, pooled_r
from ikf.estimation.model import check_error_model, default_q_bias, model_matrices
from ikf.estimation.steady_state import (RESOLUTION, OutOfRange, gain_table, steady_state, suboptimal_covariance,
                                         switching_transients)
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


def _dare_all(model, r, q, qb, dt):
    """P-, K and P+ of scipy's DARE (the oracle), the posterior from its definition."""
    F, H, Qm = _oracle_matrices(model, q, qb, dt)
    p = linalg.solve_discrete_are(F.T, H.T, Qm, np.array([[r]]))
    k = p @ H.T / ((H @ p @ H.T).item() + r)
    return p, k.ravel(), (np.eye(k.size) - k @ H) @ p


@pytest.mark.parametrize("model, qb, dt", [("random-walk", 0.0, 0.01), ("drift", 1e-8, 0.01), ("drift", 2e-8, 0.02),
                                           ("drift", 1e-4, 0.001)])
@pytest.mark.parametrize("r", [3.5e-6, 1e-4, 2.2e-3])
def test_ift_sensitivities_match_central_differences_of_solve_discrete_are(model, qb, dt, r):
    """Every derivative the implicit function theorem gives (full matrices of P- and P+,
    the gain vector; with respect to R, Q and, for the drift model, Q_b and dt) against
    central differences of scipy.linalg.solve_discrete_are."""
    q = 4e-8
    ss = steady_state(r, q, model=model, dt_s=dt, q_bias=qb if model == "drift" else None)
    theta = {"r": r, "q": q, "qb": qb, "dt": dt}
    names = ("r", "q", "qb", "dt") if model == "drift" else ("r", "q")
    for index, name in enumerate(("r", "q", "qb", "dt")):
        if name not in names:
            # the random walk has no Q_b, and dt does not enter it
            assert np.all(ss.dgain[:, index] == 0) and np.all(ss.dp_prior[..., index] == 0)
            continue
        h = 1e-4 * theta[name]
        hi = _dare_all(model, **{**theta, name: theta[name] + h})
        lo = _dare_all(model, **{**theta, name: theta[name] - h})
        for got, (a, b) in zip((ss.dp_prior[..., index], ss.dgain[:, index], ss.dp_post[..., index]),
                               zip(hi, lo)):
            fd = (a - b) / (2 * h)
            # scipy's own answers are good to about 1e-13 relative at worst here, which limits
            # the differences (not the derivatives: those match a 60-digit reference to 1e-12).
            np.testing.assert_allclose(got, fd, rtol=1e-5, atol=1e-8 * np.abs(fd).max(),
                                       err_msg=f"d/d{name}")


def test_dare_solver_agrees_with_the_closed_form():
    for r in (3e-6, 1e-4, 2e-3):
        closed = steady_state(r, 4e-8)
        dare = steady_state(r, 4e-8, method="solve_discrete_are")
        assert closed.method == "closed-form" and dare.method == "solve_discrete_are"
        np.testing.assert_allclose(dare.p_prior, closed.p_prior, rtol=1e-12)
        np.testing.assert_allclose(dare.gain, closed.gain, rtol=1e-12)
        np.testing.assert_allclose(dare.dgain, closed.dgain, rtol=1e-9)
        np.testing.assert_allclose(dare.dp_post, closed.dp_post, rtol=1e-9)
        assert dare.residual < 1e-12 and closed.residual == 0.0


def test_unknown_and_impossible_methods():
    with pytest.raises(ModelError, match="no closed form"):
        steady_state(1e-4, 4e-8, model="drift", method="closed-form")
    with pytest.raises(ModelError, match="unknown steady-state method 'newton'"):
        steady_state(1e-4, 4e-8, method="newton")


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


def _brute_all(gt, steps):
    """Brute-force switching matrix: the Riccati recursion from every bin's steady state
    with every bin's R at once, for ``steps`` cycles."""
    F, H, Qm = _matrices(gt)
    P = np.array([np.array(b.p_prior_matrix) for b in gt.bins])
    r = np.array([b.r for b in gt.bins])
    n = P.shape[-1]
    w, v = np.linalg.eigh(P)
    m = (v * w[:, None, :] ** -0.5) @ np.swapaxes(v, -1, -2)
    p = np.broadcast_to(P[:, None], (len(r), len(r), n, n)).copy()  # [i, j]: from i, with j's R
    last = np.zeros((len(r), len(r)), dtype=int)
    for k in range(steps):
        x = m[None] @ p @ m[None] - np.eye(n)
        dev = np.max(np.abs(np.linalg.eigvalsh(x)), axis=-1)
        last = np.where(dev > 0.01, k + 1, last)
        ph = p @ H.T
        s = (H @ ph)[..., 0, 0] + r[None, :]
        p = F @ (p - ph @ np.swapaxes(ph, -1, -2) / s[..., None, None]) @ F.T + Qm
    return last


def test_switching_transients_on_every_pair_by_brute_force(gains):
    want = _brute_all(gains, 4000)
    assert want.max() < 3000  # the brute force ran well past every transient
    np.testing.assert_array_equal(switching_transients(gains), want)


def test_long_transients_by_brute_force(sensor, table):
    """A slow filter (Q/R ~ 1e-7: tens of thousands of steps): still the brute-force counts."""
    gt = gain_table(sensor, table, 1e-10)
    got = switching_transients(gt)
    assert got.max() > 10_000
    np.testing.assert_array_equal(got, _brute_all(gt, int(got.max()) + 100))


def _scalar_switch(p_from, p_to, r, q, band=0.01):
    """Random walk's switching steps from the scalar Riccati recursion's own closed form
    (a Mobius map): with e = p - P, 1/e(k+1) = mu / e(k) + c, mu = ((P + r) / r)^2,
    c = (P + r) / r^2, so 1/e(k) = mu^k (1/e0 + c/(mu - 1)) - c/(mu - 1); |e| shrinks
    monotonically, so the count is the first k with |e(k)| <= band P."""
    e0 = p_from - p_to
    if abs(e0) <= band * p_to:
        return 0
    log_mu = -2 * math.log1p(-p_to / (p_to + r))
    b = (p_to + r) / r ** 2 / math.expm1(log_mu)
    a = 1 / e0 + b
    target = (1 / (band * p_to) + b) / a if e0 > 0 else (1 / (band * p_to) - b) / -a
    return math.ceil(math.log(target) / log_mu)


def test_switching_transients_of_a_very_slow_filter_match_the_scalar_closed_form(sensor, table):
    """Near the slow end of the range (time constants ~ 1e8 steps, counts ~ 1e9, which no
    iteration could reach), against the scalar recursion's own closed form."""
    q = 1e-19
    gt = gain_table(sensor, table, q)
    assert max(b.tau_steps for b in gt.bins) > 1e8
    got = switching_transients(gt)
    for i, bi in enumerate(gt.bins):
        for j, bj in enumerate(gt.bins):
            want = 0 if i == j else _scalar_switch(bi.p_prior, bj.p_prior, bj.r, q)
            assert abs(int(got[i, j]) - want) <= max(1, 1e-9 * want), (i, j)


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


def test_pbh_checks_are_structural_not_scale_bound():
    """A bias noise 38 decades below the position noise still drives the bias mode."""
    F, H, _ = model_matrices("drift", 1e30, 1e-8, 0.01)
    check_error_model(F, H, np.diag([1e30, 1e-8]), names=["e", "b"])
    with pytest.raises(ModelError, match="not stabilisable: its mode b"):
        check_error_model(F, H, np.diag([1e30, 0.0]), names=["e", "b"])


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


# -- out of range -------------------------------------------------------------------
@pytest.mark.parametrize("model, q, qb, match", [
    ("random-walk", 1e-30, None, "too small against the measurement noise .* 4.69e\\+13 steps to forget an error"),
    ("random-walk", 1e-22, None, "too small against the measurement noise .* 4.69e\\+09 steps"),
    ("drift", 1e-30, 1e-40, "too small against the measurement noise .* steps to forget an error .* raise Q or Q_b"),
    ("random-walk", 1e12, None, "too large against the measurement noise .* gain at least 1 - 2.2e-15"),
    ("drift", 1e30, None, "too large against the measurement noise .* gain at least 1 - "),
    ("drift", 4e-8, 1e100, "too large against the measurement noise"),
])
def test_parameters_out_of_range_are_refused_with_the_reason(model, q, qb, match):
    with pytest.raises(OutOfRange, match=f"^the steady state: the process noise is {match}"):
        steady_state(2.2e-3, q, model=model, q_bias=qb)


@pytest.mark.parametrize("kwargs, match", [
    (dict(q_m2=1e-300), "^Q = 1e-300 m\\^2 is out of range"),
    (dict(q_m2=1e308), "^Q = 1e\\+308 m\\^2 is out of range"),
    (dict(r_m2=1e300), "^R = 1e\\+300 m\\^2 is out of range"),
    (dict(dt_s=5e-324), "^dt = 4.941e-324 s is out of range"),
    (dict(model="drift", q_bias=1e200), "^Q_b = 1e\\+200 \\(m/s\\)\\^2 is out of range"),
])
def test_magnitudes_out_of_range(kwargs, match):
    args = {"r_m2": 1e-4, "q_m2": 4e-8, **kwargs}
    with pytest.raises(OutOfRange, match=match + ": the gain analysis takes variances and sampling times between"):
        steady_state(args.pop("r_m2"), args.pop("q_m2"), **args)


def test_the_range_edges(sensor, table):
    """Just inside the range the table is computed; its slowest and fastest filters sit
    within the resolution."""
    slow = gain_table(sensor, table, 1e-16)
    assert max(b.tau_steps for b in slow.bins) < 1 / RESOLUTION
    fast = gain_table(sensor, table, 1e3)
    assert all(b.r / b.innovation_variance > RESOLUTION for b in fast.bins)
    assert all(0 < b.pole < 1 for b in slow.bins + fast.bins)
    for gt in (slow, fast):
        assert np.all(np.isfinite(np.concatenate(list(gt.csv_columns().values()))))
