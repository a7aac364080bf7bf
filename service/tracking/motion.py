"""The two motion models of the tracking filter, as plain explicit linear algebra on floats.

- constant velocity, state ``[x, y, vx, vy]`` (m, m/s): for robots that send CSI only;
- unicycle, state ``[x, y, heading, v, omega, scale]`` (m, rad, m/s, rad/s, 1): for robots
  that send their wheel odometry, a twist that measures ``v`` and ``omega`` directly
  (robot_localization's EKF in two dimensions). The heading is what odometry adds: it turns a
  measured speed into a displacement, so fixes only have to correct the drift. ``scale`` is
  the wheels' true radius over the one the odometry assumes (a calibration error every
  odometry has, a few per cent): the robot moves by ``scale`` times the twist, and the fixes,
  which see the distance really covered, estimate it.

States are lists of floats and covariances lists of rows, as a session stores them: at four
and six states, Python floats cost less than numpy's small-matrix calls
(docs/decisions/002-filter-tuning.md). Every transition is the identity plus a few entries
(``F = I + E``), so ``F P F'`` is written out as a few row and column updates; every update
observes two adjacent components (``H`` a selection matrix), so ``S = P[i, i] + R`` and
``K = P[:, i] S^-1``, with the 2 x 2 inverse written out. ``tests/service/test_filter_motion.py``
checks each function against filterpy's Kalman filter (the unicycle's Jacobian against finite
differences); ``benchmarks/bench_kalman.py`` measures them.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

#: First index of each observed pair of components.
POSITION = 0  # x, y
HEADING = 2  # unicycle: the heading
TWIST = 3  # unicycle: v, omega
SCALE = 5  # unicycle: the wheel scale

Vec = list[float]
Mat = list[list[float]]
#: A symmetric 2 x 2 matrix as ``(S00, S01, S11)``.
Sym2 = tuple[float, float, float]


def sym2(R: np.ndarray | Mat) -> Sym2:
    """A 2 x 2 covariance as plain floats (its upper triangle)."""
    return float(R[0][0]), float(R[0][1]), float(R[1][1])


def quadratic_sym(d0: float, d1: float, S: Sym2) -> float:
    """``d' S^-1 d`` for a symmetric 2 x 2 ``S``."""
    a, b, c = S
    return (d0 * d0 * c - 2.0 * d0 * d1 * b + d1 * d1 * a) / (a * c - b * b)


def fuse(vectors: Sequence[Sequence[float]]) -> tuple[tuple[float, float], Sym2]:
    """Information-weighted mean of 2-vectors with their own covariances, and its covariance.

    Each row is ``[v0, v1, S00, S01, S11, ...]`` (the filter's kept fixes: innovation and
    covariance)."""
    i00 = i01 = i11 = w0 = w1 = 0.0
    for f in vectors:
        a, b, c = f[2], f[3], f[4]
        det = a * c - b * b
        j00, j01, j11 = c / det, -b / det, a / det
        i00, i01, i11 = i00 + j00, i01 + j01, i11 + j11
        w0 += j00 * f[0] + j01 * f[1]
        w1 += j01 * f[0] + j11 * f[1]
    det = i00 * i11 - i01 * i01
    s00, s01, s11 = i11 / det, -i01 / det, i00 / det
    return (s00 * w0 + s01 * w1, s01 * w0 + s11 * w1), (s00, s01, s11)


def mahalanobis2(x: Vec, P: Mat, z: Sequence[float], R: Sym2) -> float:
    """Squared Mahalanobis distance of a position fix from the prediction (no update)."""
    S = (P[0][0] + R[0], P[0][1] + R[1], P[1][1] + R[2])
    return quadratic_sym(z[0] - x[0], z[1] - x[1], S)


def update(
    x: Vec, P: Mat, first: int, z: Sequence[float], R: Sym2
) -> tuple[Vec, Mat, float, float]:
    """Kalman correction of the two observed components ``first, first + 1`` by ``z`` with
    covariance ``R``.

    Returns the posterior ``(x, P)``, the squared Mahalanobis distance of the innovation and
    its likelihood ``N(y; 0, S)``. ``P - K S K'`` is made exactly symmetric, which keeps it a
    covariance at these sizes (checked against filterpy's Joseph form in the tests).
    """
    i, j = first, first + 1
    y0, y1 = z[0] - x[i], z[1] - x[j]
    s00, s01, s11 = P[i][i] + R[0], P[i][j] + R[1], P[j][j] + R[2]
    det = s00 * s11 - s01 * s01
    a, b, c = s11 / det, -s01 / det, s00 / det  # S^-1
    d2 = y0 * (a * y0 + b * y1) + y1 * (b * y0 + c * y1)
    # u = P[:, (i, j)], K = u S^-1; P - K u'
    u = [(row[i], row[j]) for row in P]
    K = [(a * u0 + b * u1, b * u0 + c * u1) for u0, u1 in u]
    x = [xr + k0 * y0 + k1 * y1 for xr, (k0, k1) in zip(x, K, strict=True)]
    P = [
        [p - k0 * u0 - k1 * u1 for p, (u0, u1) in zip(row, u, strict=True)]
        for row, (k0, k1) in zip(P, K, strict=True)
    ]
    for r in range(1, len(P)):  # exactly symmetric: the upper triangle mirrored
        Pr = P[r]
        for q in range(r):
            Pr[q] = P[q][r]
    return x, P, d2, math.exp(-0.5 * d2) / (2 * math.pi * math.sqrt(det))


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


def cv_predict(x: Vec, P: Mat, dt: float, variance: float) -> tuple[Vec, Mat]:
    """``x = F x``, ``P = F P F' + Q(dt)`` (:func:`cv_process_noise` of ``variance``)."""
    p0, p1, p2, p3 = P
    r0 = [a + dt * c for a, c in zip(p0, p2, strict=True)]
    r1 = [b + dt * d for b, d in zip(p1, p3, strict=True)]
    rows = [r0, r1, p2[:], p3[:]]
    for row in rows:
        row[0] += dt * row[2]
        row[1] += dt * row[3]
    a, b, c = dt**4 / 4 * variance, dt**3 / 2 * variance, dt**2 * variance
    r0[0] += a
    r0[2] += b
    r1[1] += a
    r1[3] += b
    rows[2][0] += b
    rows[2][2] += c
    rows[3][1] += b
    rows[3][3] += c
    return [x[0] + dt * x[2], x[1] + dt * x[3], x[2], x[3]], rows


# --- unicycle -------------------------------------------------------------------------------


def wrap(angle: float) -> float:
    """An angle in [-pi, pi)."""
    return (angle + math.pi) % (2 * math.pi) - math.pi


def unicycle_predict(
    x: Vec, P: Mat, dt: float, accel_var: float, alpha_var: float, scale_var: float = 0.0
) -> tuple[Vec, Mat]:
    """EKF prediction over ``dt``: the pose moves along the heading at mid-step by the wheel
    scale times the odometry's twist; ``v`` and ``omega`` are random walks driven by white
    acceleration (``accel_var``, (m/s^2)^2) and angular acceleration (``alpha_var``,
    (rad/s^2)^2), the scale one of ``scale_var`` per second."""
    px, py, th, v, w, k = x
    kv = k * v
    mid = th + 0.5 * k * w * dt
    c, s = math.cos(mid), math.sin(mid)
    x = [px + kv * c * dt, py + kv * s * dt, wrap(th + k * w * dt), v, w, k]
    # F = I + E with E's entries in rows 0-2 (columns 2-5): F P F' as those rows, then columns
    half = 0.5 * dt * dt
    e02, e03, e04, e05 = (
        -kv * s * dt,
        k * c * dt,
        -kv * s * half * k,
        v * c * dt - kv * s * half * w,
    )
    e12, e13, e14, e15 = kv * c * dt, k * s * dt, kv * c * half * k, v * s * dt + kv * c * half * w
    e24, e25 = k * dt, w * dt
    P0, P1, P2, P3, P4, P5 = P
    P = [
        [
            a + e02 * b + e03 * d + e04 * f + e05 * g
            for a, b, d, f, g in zip(P0, P2, P3, P4, P5, strict=True)
        ],
        [
            a + e12 * b + e13 * d + e14 * f + e15 * g
            for a, b, d, f, g in zip(P1, P2, P3, P4, P5, strict=True)
        ],
        [b + e24 * f + e25 * g for b, f, g in zip(P2, P4, P5, strict=True)],
        P3[:],
        P4[:],
        P5[:],
    ]
    for row in P:
        r2, r3, r4, r5 = row[2], row[3], row[4], row[5]
        row[0] += e02 * r2 + e03 * r3 + e04 * r4 + e05 * r5
        row[1] += e12 * r2 + e13 * r3 + e14 * r4 + e15 * r5
        row[2] = r2 + e24 * r4 + e25 * r5
    # v and omega: the white-noise-acceleration blocks of a (position, speed) pair, whose
    # position part is spread along the heading for v and on the heading for omega.
    q0, q1, q2 = dt**4 / 4, dt**3 / 2, dt**2
    a0, a1, a2 = accel_var * q0, accel_var * q1, accel_var * q2
    b0, b1, b2 = alpha_var * q0, alpha_var * q1, alpha_var * q2
    P[0][0] += a0 * c * c
    P[1][1] += a0 * s * s
    P[0][1] += a0 * c * s
    P[1][0] += a0 * c * s
    P[0][3] += a1 * c
    P[3][0] += a1 * c
    P[1][3] += a1 * s
    P[3][1] += a1 * s
    P[3][3] += a2
    P[2][2] += b0
    P[2][4] += b1
    P[4][2] += b1
    P[4][4] += b2
    P[5][5] += scale_var * dt
    return x, P


def unicycle_from_cv(
    x: Vec, P: Mat, heading: float | None, heading_var: float, scale: tuple[float, float]
) -> tuple[Vec, Mat]:
    """A constant-velocity state as a unicycle one: the heading from the velocity (or given),
    the speed its norm, no turn, the wheel ``scale`` (mean, variance) as last known;
    positions keep their covariance."""
    vx, vy = x[2], x[3]
    th = math.atan2(vy, vx) if heading is None else heading
    k, k_var = scale
    out = [x[0], x[1], th, math.hypot(vx, vy) / k, 0.0, k]
    Pu = [[0.0] * 6 for _ in range(6)]
    Pu[0][0], Pu[0][1], Pu[1][0], Pu[1][1] = P[0][0], P[0][1], P[1][0], P[1][1]
    Pu[2][2] = heading_var
    Pu[3][3] = (P[2][2] + P[3][3]) / 2
    Pu[4][4] = 1.0
    Pu[5][5] = k_var
    return out, Pu


def unicycle_velocity(x: Sequence[float]) -> tuple[float, float]:
    """(vx, vy) of a unicycle state: the wheel scale times the odometry's speed."""
    speed = x[5] * x[3]
    return float(speed * math.cos(x[2])), float(speed * math.sin(x[2]))


def mixture_moments(hypotheses: Sequence[tuple[float, Vec, Mat]]) -> tuple[Vec, Mat]:
    """The Gaussian with the mean and covariance of a weighted mixture of unicycle states
    (weights summing to 1): the heading averaged on the circle, its spread across the
    hypotheses part of the covariance."""
    s = sum(w * math.sin(x[HEADING]) for w, x, _ in hypotheses)
    c = sum(w * math.cos(x[HEADING]) for w, x, _ in hypotheses)
    centre = math.atan2(s, c)
    n = len(hypotheses[0][1])
    offsets = []
    for _, x, _ in hypotheses:
        d = list(x)
        d[HEADING] = centre + wrap(x[HEADING] - centre)  # the copy nearest the centre
        offsets.append(d)
    mean = [
        sum(w * d[j] for (w, _, _), d in zip(hypotheses, offsets, strict=True)) for j in range(n)
    ]
    P = [[0.0] * n for _ in range(n)]
    for (w, _, Pi), d in zip(hypotheses, offsets, strict=True):
        e = [d[j] - mean[j] for j in range(n)]
        for r in range(n):
            Pr, Pir, er = P[r], Pi[r], w * e[r]
            for q in range(n):
                Pr[q] += w * Pir[q] + er * e[q]
    mean[HEADING] = wrap(mean[HEADING])
    return mean, P
