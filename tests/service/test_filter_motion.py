"""The hand-written linear algebra of service.motion against filterpy, and the unicycle model."""

from __future__ import annotations

import math

import numpy as np
import pytest
from filterpy.common import Q_discrete_white_noise
from filterpy.kalman import IMMEstimator, KalmanFilter

from service import motion


def _random_cov(rng: np.random.Generator, n: int) -> np.ndarray:
    A = rng.normal(size=(n, n))
    return A @ A.T + n * np.eye(n)


def test_cv_predict_matches_filterpy() -> None:
    rng = np.random.default_rng(0)
    x, P, dt, q = rng.normal(size=4), _random_cov(rng, 4), 0.23, 0.7
    kf = KalmanFilter(dim_x=4, dim_z=2)
    kf.x, kf.P = x.reshape(4, 1).copy(), P.copy()
    kf.F = motion.cv_transition(dt)
    kf.Q = Q_discrete_white_noise(dim=2, dt=dt, var=q, block_size=2, order_by_dim=False)
    kf.predict()
    x2, P2 = motion.cv_predict(x, P, dt, motion.cv_process_noise(dt, q))
    np.testing.assert_allclose(motion.cv_process_noise(dt, q), kf.Q, rtol=1e-12)
    np.testing.assert_allclose(x2, kf.x.reshape(4), rtol=1e-12)
    np.testing.assert_allclose(P2, kf.P, rtol=1e-12)


@pytest.mark.parametrize("first", [motion.POSITION, motion.TWIST])
def test_update_of_observed_components_matches_filterpy(first: int) -> None:
    rng = np.random.default_rng(1)
    n = 5
    x, P, R, z = rng.normal(size=n), _random_cov(rng, n), _random_cov(rng, 2), rng.normal(size=2)
    kf = KalmanFilter(dim_x=n, dim_z=2)
    kf.x, kf.P, kf.R = x.reshape(n, 1).copy(), P.copy(), R
    kf.H = np.zeros((2, n))
    kf.H[0, first] = kf.H[1, first + 1] = 1.0
    kf.update(z.reshape(2, 1))
    x2, P2, d2, likelihood = motion.update(x, P, first, z, R)
    np.testing.assert_allclose(x2, kf.x.reshape(n), rtol=1e-10)
    np.testing.assert_allclose(P2, kf.P, rtol=1e-10, atol=1e-12)  # filterpy: Joseph form
    assert d2 == pytest.approx(kf.mahalanobis**2, rel=1e-10)
    assert likelihood == pytest.approx(kf.likelihood, rel=1e-10)


def test_imm_matches_filterpy_estimator() -> None:
    """Mixing, per-model filters, mode probabilities and the combination, over 30 frames."""
    rng = np.random.default_rng(2)
    dt, qs, switch = 0.25, (1e-4, 0.5), 0.1
    R = np.diag([0.04, 0.09])
    filters = []
    for q in qs:
        kf = KalmanFilter(dim_x=4, dim_z=2)
        kf.x = np.array([[0.0], [0.0], [0.1], [0.0]])
        kf.P = np.diag([0.01, 0.01, 0.1, 0.1])
        kf.F = motion.cv_transition(dt)
        kf.Q = motion.cv_process_noise(dt, q)
        kf.H = np.eye(2, 4)
        kf.R = R
        filters.append(kf)
    M = np.array([[1 - switch, switch], [switch, 1 - switch]])
    imm = IMMEstimator(filters, np.array([0.5, 0.5]), M)
    X = np.array([[0.0, 0.0, 0.1, 0.0]] * 2)
    Ps = np.array([np.diag([0.01, 0.01, 0.1, 0.1])] * 2)
    Qs = np.stack([motion.cv_process_noise(dt, q) for q in qs])
    mu = np.array([0.5, 0.5])
    for k in range(30):
        truth = np.array([0.1 * k * dt, 0.3 * math.sin(0.2 * k)])
        z = truth + rng.normal(0.0, 0.2, 2)
        imm.predict()
        imm.update(z.reshape(2, 1))
        X, Ps, c = motion.imm_mix(X, Ps, mu, switch)
        X, Ps = motion.cv_predict_models(X, Ps, dt, Qs)
        for j, kf in enumerate(imm.filters):  # each model's prior
            np.testing.assert_allclose(X[j], kf.x_prior.reshape(4), rtol=1e-8, atol=1e-12)
            np.testing.assert_allclose(Ps[j], kf.P_prior, rtol=1e-8, atol=1e-12)
        X, Ps, like = motion.update_models(X, Ps, z, R)
        np.testing.assert_allclose(like, imm.likelihood, rtol=1e-8)
        mu = c * like / float((c * like).sum())
        x, P = motion.imm_combine(X, Ps, mu)
        np.testing.assert_allclose(mu, imm.mu, rtol=1e-8)
        np.testing.assert_allclose(x, imm.x.reshape(4), rtol=1e-8, atol=1e-12)
        np.testing.assert_allclose(P, imm.P, rtol=1e-8, atol=1e-12)


def test_unicycle_jacobian_matches_finite_differences() -> None:
    x = np.array([0.3, -0.2, 0.7, 0.06, 0.5])
    dt, eps = 0.086, 1e-7
    x1, P1 = motion.unicycle_predict(x, np.zeros((5, 5)), dt, 0.0, 0.0)
    F = np.empty((5, 5))
    for j in range(5):
        d = np.zeros(5)
        d[j] = eps
        F[:, j] = (motion.unicycle_predict(x + d, np.zeros((5, 5)), dt, 0.0, 0.0)[0] - x1) / eps
    P = np.diag([1.0, 2.0, 3.0, 4.0, 5.0])
    _, P2 = motion.unicycle_predict(x, P, dt, 0.0, 0.0)
    np.testing.assert_allclose(P2, F @ P @ F.T, rtol=1e-5, atol=1e-9)
    assert not P1.any()  # no process noise asked, none added


def test_unicycle_follows_a_circle() -> None:
    """Constant v and omega: the mid-heading step stays on the circle (radius v / omega)."""
    v, w, dt = 0.06, 0.77, 0.086
    x = np.array([0.0, 0.0, 0.0, v, w])
    P = np.zeros((5, 5))
    for _ in range(int(2 * math.pi / w / dt)):
        x, P = motion.unicycle_predict(x, P, dt, 1e-3, 1e-2)
    radius = v / w
    assert math.hypot(x[0], x[1] - radius) == pytest.approx(radius, rel=2e-3)
    assert np.all(np.linalg.eigvalsh(P) > -1e-15)


def test_heading_wrap_and_velocity() -> None:
    assert motion.wrap(3 * math.pi / 2) == pytest.approx(-math.pi / 2)
    vx, vy = motion.unicycle_velocity(np.array([0, 0, math.pi / 2, 2.0, 0]))
    assert (vx, vy) == pytest.approx((0.0, 2.0), abs=1e-12)
