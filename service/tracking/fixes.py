"""What the tuned filter reads from its fixes: how far beyond their stated covariance they err
(the misfit) and how likely a track makes one.

The bundle's uncertainty is calibrated on clean CSI; on noisy CSI its fixes err several times
their stated sigma, and the gate, the update and the kidnapping test weigh them so.
"""

from __future__ import annotations

import math

from service.tracking import motion
from service.tracking.motion import Mat, Vec

#: Fixes kept for the kidnapping test and the misfit (at least ``4 * reinit_after``).
KEPT_FIXES = 12
#: Median of a chi-square with 2 degrees of freedom.
CHI2_MEDIAN = 2 * math.log(2)
#: The chi-square's 95 % quantile at 2 degrees of freedom: a fix lies inside its stated 95 %
#: ellipse around the truth while its squared distance in stated sigmas is below this.
CHI2_95 = -2.0 * math.log(0.05)
#: The latest fixes a session's fit counts, and how many it needs before it tells anything.
FIT_FIXES = KEPT_FIXES
FIT_MIN_FIXES = KEPT_FIXES // 2
#: More than this share of the fixes outside their 95 % ellipses (fewer than half inside: the
#: test ``hynn site-check`` applies to a bundle on a survey) is a misfit.
MISFIT_SHARE = 0.5
#: Degrees of freedom of the Student-t likelihood that weighs a track by a fix: fixes err with
#: heavier tails than a Gaussian's, and one outlier must not rule a track out.
WEIGHT_DOF = 4.0


def scaled(k: float, S: motion.Sym2) -> motion.Sym2:
    return k * S[0], k * S[1], k * S[2]


def fix_log_likelihood(z: tuple[float, float], x: Vec, P: Mat, R: motion.Sym2) -> float:
    """Log of a fix's Student-t likelihood (:data:`WEIGHT_DOF`) under a track's predicted
    position (covariance ``P``'s position block plus ``R``), up to a constant."""
    S = (P[0][0] + R[0], P[0][1] + R[1], P[1][1] + R[2])
    det = S[0] * S[2] - S[1] * S[1]
    d2 = motion.quadratic_sym(z[0] - x[0], z[1] - x[1], S)
    nu = WEIGHT_DOF
    return -(nu + 2) / 2 * math.log1p(d2 / nu) - 0.5 * math.log(det)


def fix_misfit(d2: float, P: Mat, R: motion.Sym2) -> float:
    """How many times its stated covariance ``R`` one fix's error looked: if the errors'
    covariance is ``k R``, the squared Mahalanobis distance ``d2`` from the prediction
    (covariance ``P + R``) is about ``(r + k) / (r + 1)`` times a chi-square (``r`` the
    prediction's spread ``tr P / tr R``); its median, 2 ln 2, gives ``k``."""
    r = (P[0][0] + P[1][1]) / (R[0] + R[2])
    return (d2 / CHI2_MEDIAN) * (1.0 + r) - r


def misfit(fixes: list[list[float]]) -> float:
    """How many times its stated covariance a fix's error covariance is (at least 1): the
    median of the kept fixes' own estimates, robust to outliers."""
    return median_misfit([f[5] for f in fixes])


def median_misfit(estimates: list[float]) -> float:
    """The median of fixes' own misfit estimates (:func:`fix_misfit`), at least 1."""
    k = sorted(estimates)
    n = len(k)
    return max(1.0, k[n // 2] if n % 2 else 0.5 * (k[n // 2 - 1] + k[n // 2]))


def outside_share(fit: list[float]) -> float | None:
    """The share of a session's fixes outside their stated 95 % ellipse around the truth,
    from how far its latest ones erred from the track (``fit``: each one's
    :func:`fix_misfit`): fixes whose errors' covariance is ``k R`` fall outside with
    probability ``exp(-CHI2_95 / 2k)``, 0.05 for fixes as good as they state. None before
    :data:`FIT_MIN_FIXES` fixes."""
    if len(fit) < FIT_MIN_FIXES:
        return None
    k = median_misfit(fit)
    return math.exp(-CHI2_95 / (2.0 * k))


def misfitting(share: float | None) -> bool | None:
    """Do the fixes err beyond what they state (:data:`MISFIT_SHARE`)? None: too few yet."""
    return None if share is None else share > MISFIT_SHARE
