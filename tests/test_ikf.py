import numpy as np
import pytest
from filterpy.kalman import KalmanFilter


from ikf.estimation.filtering import filter_pass, paper_filter


from ikf.core.kalman import step


def filterpy_pass(z, r, q, p0):
    """The same model through filterpy's KalmanFilter: update (unless missed), then predict."""
    kf = KalmanFilter(dim_x=1, dim_z=1)
    kf.x = np.zeros((1, 1))
    kf.P = np.array([[p0]])
    kf.F = np.eye(1)
    kf.H = np.eye(1)
    kf.Q = np.array([[q]])
    err, p, gain = [], [], []
    for zk, rk in zip(z, r):
        if np.isfinite(zk) and np.isfinite(rk):
            kf.update(np.array([[zk]]), R=np.array([[rk]]))
            gain.append(kf.K[0, 0])
        else:
            gain.append(0.0)
        err.append(kf.x[0, 0])
        p.append(kf.P[0, 0])
        kf.predict()
    return np.array(err), np.array(p), np.array(gain)


@pytest.fixture
def measurements(rng):
    n = 3000
    truth = np.cumsum(rng.normal(0, 1e-3, n))
    r = rng.choice([1e-5, 4e-4, 2e-3], n)  # R switched per step, as per voltage bin
    z = truth + rng.normal(0, np.sqrt(r))
    z[rng.random(n) < 0.05] = np.nan  # missed observations
    return z, r


def test_equals_filterpy_with_the_same_per_step_r(measurements):
    z, r = measurements
    result = filter_pass(z, r, 1e-6, 0.0, 1e-4)
    err, p, gain = filterpy_pass(z, r, 1e-6, 1e-4)
    np.testing.assert_allclose(result.err_post, err, rtol=0, atol=1e-12)
    np.testing.assert_allclose(result.p_post, p, rtol=1e-12, atol=0)
    np.testing.assert_allclose(result.gain, gain, rtol=1e-12, atol=1e-15)
    np.testing.assert_array_equal(result.observed, np.isfinite(z))


def test_batch_compiled_and_python_passes_agree(measurements):
    z, r = measurements
    batch = np.column_stack([z, z[::-1], 2 * z])
    compiled = filter_pass(batch, r, 1e-6, [0.0, 0.1, -0.1], [1e-4, 1e-3, 1e-2])
    python = filter_pass(batch, r, 1e-6, [0.0, 0.1, -0.1], [1e-4, 1e-3, 1e-2], compiled=False)
    for field in ("err_post", "p_post", "gain", "err_prior", "p_prior", "innovation", "innovation_variance"):
        np.testing.assert_array_equal(getattr(compiled, field), getattr(python, field))
    single = filter_pass(batch[:, 1], r, 1e-6, 0.1, 1e-3)
    np.testing.assert_array_equal(single.err_post, compiled.err_post[:, 1])


def test_covariance_converges_to_the_closed_form_steady_state():
    q, r = 1e-6, 4e-4
    result = filter_pass(np.zeros(5000), r, q, 0.0, 1.0)
    # Scalar DARE: P- = P- R / (P- + R) + Q  =>  P- = (Q + sqrt(Q^2 + 4 Q R)) / 2
    p_prior = (q + np.sqrt(q * q + 4 * q * r)) / 2
    assert result.p_prior[-1] == pytest.approx(p_prior, rel=1e-12)
    assert result.gain[-1] == pytest.approx(p_prior / (p_prior + r), rel=1e-12)
    assert result.p_post[-1] == pytest.approx(p_prior * r / (p_prior + r), rel=1e-12)


def test_missed_observation_predicts_only():
    out = step(0.2, 1e-3, float("nan"), 1e-4, 1e-6)
    err_post, p_post, gain, innovation, _, observed, err_next, p_next = out
    assert (err_post, p_post, gain, observed) == (0.2, 1e-3, 0.0, False)
    assert np.isnan(innovation) and err_next == 0.2 and p_next == pytest.approx(1e-3 + 1e-6)
    result = filter_pass([np.nan, np.nan, 0.01], np.inf, 1e-6, 0.0, 1e-4)
    assert not result.observed.any() and np.all(result.gain == 0)


def test_prior_and_innovation_views_are_consistent(measurements):
    z, r = measurements
    result = filter_pass(z, r, 1e-6, 0.0, 1e-4)
    observed = result.observed
    np.testing.assert_allclose(result.p_post[observed],
                               (1 - result.gain[observed]) * result.p_prior[observed], rtol=1e-12)
    np.testing.assert_allclose(result.innovation[observed], (z - result.err_prior)[observed], rtol=1e-12)
    np.testing.assert_allclose(result.innovation_variance[observed], (result.p_prior + r)[observed], rtol=1e-12)


def test_paper_form_follows_the_papers_equations_literally(rng):
    x_encoder = np.cumsum(rng.normal(0, 1e-3, 200)) + 0.5
    x_sensor = x_encoder + rng.normal(0, 0.01, 200)
    r, q = 1e-4, 1e-6
    paper = paper_filter(x_encoder, x_sensor, r, q, 0.0, 1e-4)
    # Equations (2)-(4) of the paper, transcribed (P for its misprinted x_sensor):
    # err(k) = x_ideal(k) - x_sensor(k), z(k) = err(k) + w(k);
    # err(k+1|k) = err(k|k), P(k+1|k) = P(k|k) + Q; K = P(k+1|k) / (P(k+1|k) + R);
    # err(k+1|k+1) = err(k+1|k) + K (z(k+1) - err(k+1|k)); P(k+1|k+1) = (1 - K) P(k+1|k).
    err_pred, p_pred = 0.0, 1e-4
    for k in range(200):
        z = x_encoder[k] - x_sensor[k]
        gain = p_pred / (p_pred + r)
        err_upd = err_pred + gain * (z - err_pred)
        p_upd = (1 - gain) * p_pred
        assert paper.err_post[k] == pytest.approx(err_upd, abs=1e-15)
        assert paper.p_post[k] == pytest.approx(p_upd, rel=1e-14)
        err_pred, p_pred = err_upd, p_upd + q


@pytest.mark.parametrize("kwargs, message", [
    (dict(r=-1e-4), r"R must be > 0 m\^2, got -0\.0001"),
    (dict(r=0.0), r"R must be > 0 m\^2, got 0\.0"),
    (dict(q=0.0), r"Q must be finite and > 0 m\^2, got 0\.0"),
    (dict(q=np.inf), r"Q must be finite and > 0"),
    (dict(r=np.ones(7)), r"R has shape \(7,\); expected a scalar, \(4,\)"),
    (dict(z=np.ones((2, 2, 2))), r"z must have shape \(T,\) or \(T, B\)"),
    (dict(z=[0.0, np.inf, 0.0, 0.0]), r"z must be finite or NaN \(missed\), got inf at step 1"),
    (dict(p0=-1.0), r"p0 must be > 0, got -1\.0"),
])
def test_bad_filter_inputs_are_named(kwargs, message):
    args = dict(z=np.zeros(4), r=1e-4, q=1e-6, err0=0.0, p0=1e-4)
    args.update(kwargs)
    with pytest.raises(ValueError, match=message):
        filter_pass(**args)
