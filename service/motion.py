"""The two motion models of the tracking filter, as plain explicit linear algebra on numpy.

- constant velocity, state ``[x, y, vx, vy]`` (m, m/s): for robots that send CSI only;
- unicycle, state ``[x, y, heading, v, omega]`` (m, rad, m/s, rad/s): for robots that send
  their wheel odometry, a twist that measures ``v`` and ``omega`` directly (robot_localization's
  EKF in two dimensions). The heading is what odometry adds: it turns a measured speed into a
  displacement, so fixes only have to correct the drift.

Every update observes two adjacent components of the state (``H`` a selection matrix), which
lets it skip ``H``'s products: ``S = P[i, i] + R``, ``K = P[:, i] S^-1``. The 2 x 2 inverse is
written out. ``tests/service/test_filter_motion.py`` checks each function against filterpy's
Kalman filters; ``benchmarks/bench_kalman.py`` measures them.
"""

from __future__ import annotations

import math

import numpy as np

#: First index of each observed pair of components.
POSITION = 0  # x, y
TWIST = 3  # unicycle: v, omega


def inverse2(S: np.ndarray) -> np.ndarray:
    """The inverse of a 2 x 2 matrix (positive definite here: a covariance)."""
    a, b, c, d = float(S[0, 0]), float(S[0, 1]), float(S[1, 0]), float(S[1, 1])
    det = a * d - b * c
    return np.array([[d / det, -b / det], [-c / det, a / det]])


def update(
    x: np.ndarray, P: np.ndarray, first: int, z: np.ndarray, R: np.ndarray
) -> tuple[np.ndarray, np.ndarray, float, float]:
    """Kalman correction of the two observed components ``first, first + 1`` by ``z`` with
    covariance ``R``.

    Returns the posterior ``(x, P)``, the squared Mahalanobis distance of the innovation and
    its likelihood ``N(y; 0, S)``. ``P - K S K'`` is symmetrised, which keeps it a covariance
    at these sizes (checked against filterpy's Joseph form in the tests).
    """
    o = slice(first, first + 2)
    y = z - x[o]
    S = P[o, o] + R
    det = float(S[0, 0] * S[1, 1] - S[0, 1] * S[1, 0])
    S_inv = inverse2(S)
    d2 = float(y @ S_inv @ y)
    PHt = P[:, o]
    K = PHt @ S_inv
    P = P - K @ PHt.T
    P = 0.5 * (P + P.T)
    return x + K @ y, P, d2, math.exp(-0.5 * d2) / (2 * math.pi * math.sqrt(det))


def quadratic2(d0: float, d1: float, S: np.ndarray) -> float:
    """``d' S^-1 d`` for a 2-vector and a 2 x 2 covariance, in plain floats."""
    a, b, c, e = float(S[0, 0]), float(S[0, 1]), float(S[1, 0]), float(S[1, 1])
    return (d0 * d0 * e - d0 * d1 * (b + c) + d1 * d1 * a) / (a * e - b * c)


def quadratic_sym(d0: float, d1: float, S: tuple[float, float, float]) -> float:
    """``d' S^-1 d`` for a symmetric 2 x 2 ``S`` given as ``(S00, S01, S11)``."""
    a, b, c = S
    return (d0 * d0 * c - 2.0 * d0 * d1 * b + d1 * d1 * a) / (a * c - b * b)


def fuse(
    fixes: list[list[float]],
) -> tuple[tuple[float, float], tuple[float, float, float]]:
    """Information-weighted mean of 2-vectors with their own covariances, and its covariance.

    Each row is ``[..., ..., ..., v0, v1, S00, S01, S11]`` (the filter's kept fixes: the
    vector is the innovation). Both come back as plain floats, ``(S00, S01, S11)``."""
    i00 = i01 = i11 = w0 = w1 = 0.0
    for f in fixes:
        a, b, c = f[5], f[6], f[7]
        det = a * c - b * b
        j00, j01, j11 = c / det, -b / det, a / det
        i00, i01, i11 = i00 + j00, i01 + j01, i11 + j11
        w0 += j00 * f[3] + j01 * f[4]
        w1 += j01 * f[3] + j11 * f[4]
    det = i00 * i11 - i01 * i01
    s00, s01, s11 = i11 / det, -i01 / det, i00 / det
    return (s00 * w0 + s01 * w1, s01 * w0 + s11 * w1), (s00, s01, s11)


def mahalanobis2(x: np.ndarray, P: np.ndarray, z: np.ndarray, R: np.ndarray) -> float:
    """Squared Mahalanobis distance of a position fix from the prediction (no update)."""
    return quadratic2(float(z[0] - x[0]), float(z[1] - x[1]), P[:2, :2] + R)


# --- constant velocity ----------------------------------------------------------------------


def cv_transition(dt: float) -> np.ndarray:
    """``F(dt)`` for the state order ``[x, y, vx, vy]``."""
    F = np.eye(4)
    F[0, 2] = F[1, 3] = dt
    return F


def cv_process_noise(dt: float, variance: float) -> np.ndarray:
    """White-noise acceleration ``Q(dt)`` in the order ``[x, y, vx, vy]`` (filterpy's
    ``Q_discrete_white_noise(2, dt, var, block_size=2, order_by_dim=False)``)."""
    a, b, c = dt**4 / 4 * variance, dt**3 / 2 * variance, dt**2 * variance
    return np.array([[a, 0, b, 0], [0, a, 0, b], [b, 0, c, 0], [0, b, 0, c]])


def cv_predict(
    x: np.ndarray, P: np.ndarray, dt: float, Q: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """``x = F x``, ``P = F P F' + Q`` with ``F`` written out."""
    x = np.array([x[0] + dt * x[2], x[1] + dt * x[3], x[2], x[3]])
    FP = P.copy()
    FP[:2] += dt * P[2:]
    FPF = FP.copy()
    FPF[:, :2] += dt * FP[:, 2:]
    return x, FPF + Q


# --- unicycle -------------------------------------------------------------------------------


def wrap(angle: float) -> float:
    """An angle in [-pi, pi)."""
    return (angle + math.pi) % (2 * math.pi) - math.pi


def unicycle_predict(
    x: np.ndarray, P: np.ndarray, dt: float, accel_var: float, alpha_var: float
) -> tuple[np.ndarray, np.ndarray]:
    """EKF prediction over ``dt``: the pose moves along the heading at mid-step, ``v`` and
    ``omega`` are random walks driven by white acceleration (``accel_var``, (m/s^2)^2) and
    angular acceleration (``alpha_var``, (rad/s^2)^2)."""
    px, py, th, v, w = (float(s) for s in x)
    mid = th + 0.5 * w * dt
    c, s = math.cos(mid), math.sin(mid)
    x = np.array([px + v * c * dt, py + v * s * dt, wrap(th + w * dt), v, w])
    vsdt, vcdt, half = v * s * dt, v * c * dt, 0.5 * dt
    F = np.array(
        [
            [1.0, 0.0, -vsdt, c * dt, -vsdt * half],
            [0.0, 1.0, vcdt, s * dt, vcdt * half],
            [0.0, 0.0, 1.0, 0.0, dt],
            [0.0, 0.0, 0.0, 1.0, 0.0],
            [0.0, 0.0, 0.0, 0.0, 1.0],
        ]
    )
    # v and omega: the white-noise-acceleration blocks of a (position, speed) pair, whose
    # position part is spread along the heading for v and on the heading for omega.
    q0, q1, q2 = dt**4 / 4, dt**3 / 2, dt**2
    a0, a1, a2 = accel_var * q0, accel_var * q1, accel_var * q2
    b0, b1, b2 = alpha_var * q0, alpha_var * q1, alpha_var * q2
    Q = np.array(
        [
            [a0 * c * c, a0 * c * s, 0.0, a1 * c, 0.0],
            [a0 * c * s, a0 * s * s, 0.0, a1 * s, 0.0],
            [0.0, 0.0, b0, 0.0, b1],
            [a1 * c, a1 * s, 0.0, a2, 0.0],
            [0.0, 0.0, b1, 0.0, b2],
        ]
    )
    return x, F @ P @ F.T + Q


def unicycle_from_cv(
    x: np.ndarray, P: np.ndarray, heading: float | None, heading_var: float
) -> tuple[np.ndarray, np.ndarray]:
    """A constant-velocity state as a unicycle one: the heading from the velocity (or given),
    the speed its norm, no turn; positions keep their covariance."""
    vx, vy = float(x[2]), float(x[3])
    th = math.atan2(vy, vx) if heading is None else heading
    out = np.array([x[0], x[1], th, math.hypot(vx, vy), 0.0])
    Pu = np.zeros((5, 5))
    Pu[:2, :2] = P[:2, :2]
    Pu[2, 2] = heading_var
    Pu[3, 3] = float(P[2, 2] + P[3, 3]) / 2
    Pu[4, 4] = 1.0
    return out, Pu


def unicycle_velocity(x: np.ndarray) -> tuple[float, float]:
    """(vx, vy) of a unicycle state."""
    return float(x[3] * math.cos(x[2])), float(x[3] * math.sin(x[2]))


# --- interacting multiple models (constant velocity, two process noises) ---------------------
# The models' states are stacked, [2, 4] and [2, 4, 4], so each IMM step is a few numpy calls.


def imm_mix(
    X: np.ndarray, Ps: np.ndarray, mu: np.ndarray, switch: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The IMM's interaction step for two models that swap with probability ``switch``:
    each model restarts from the mixture the other one's state contributes to; also returns
    the predicted mode probabilities (``c_j``)."""
    T = np.array([[1 - switch, switch], [switch, 1 - switch]])
    c = T.T @ mu
    W = T * mu[:, None] / c[None, :]  # W[i, j]: share of model i in model j's start
    X0 = W.T @ X
    D = X[None, :, :] - X0[:, None, :]  # D[j, i] = X[i] - X0[j]
    spread = (D * W.T[:, :, None]).transpose(0, 2, 1) @ D  # sum_i W[i, j] D[j, i] D[j, i]'
    n = X.shape[1]
    return X0, (W.T @ Ps.reshape(2, -1)).reshape(2, n, n) + spread, c


def cv_predict_models(
    X: np.ndarray, Ps: np.ndarray, dt: float, Qs: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """:func:`cv_predict` of every model at once (``Qs`` [2, 4, 4])."""
    F = cv_transition(dt)
    return X @ F.T, F @ Ps @ F.T + Qs


#: Signs of the adjugate of a 2 x 2 matrix.
_ADJUGATE_SIGNS = np.array([[1.0, -1.0], [-1.0, 1.0]])


def update_models(
    X: np.ndarray, Ps: np.ndarray, z: np.ndarray, R: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`update` of every model's position by one fix; returns each one's likelihood."""
    y = (z - X[:, :2])[:, :, None]
    S = Ps[:, :2, :2] + R
    det = S[:, 0, 0] * S[:, 1, 1] - S[:, 0, 1] * S[:, 1, 0]
    S_inv = S[:, ::-1, ::-1].transpose(0, 2, 1) * _ADJUGATE_SIGNS / det[:, None, None]
    Sy = S_inv @ y
    d2 = (y * Sy).sum(axis=(1, 2))
    PHt = Ps[:, :, :2]
    K = PHt @ S_inv
    P = Ps - K @ PHt.transpose(0, 2, 1)
    P = 0.5 * (P + P.transpose(0, 2, 1))
    X = X + (PHt @ Sy)[:, :, 0]
    return X, P, np.exp(-0.5 * d2) / (2 * math.pi * np.sqrt(det))


def imm_combine(X: np.ndarray, Ps: np.ndarray, mu: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The moment-matched mixture of the models' estimates."""
    x = mu @ X
    D = X - x
    n = X.shape[1]
    return x, (mu @ Ps.reshape(2, -1)).reshape(n, n) + (D.T * mu) @ D
