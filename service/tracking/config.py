"""How a session's filter is configured: what its user chooses (:class:`KalmanConfig`, the API's
``kalman`` options), the tuned filter's fixed choices (:class:`FilterTuning`), the particle
filter's (:class:`ParticleTuning`) and the adaptive filter's (:class:`AdaptiveTuning`)."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

KalmanMode = Literal["tuned", "paper", "mcl", "adaptive"]


@dataclass(frozen=True)
class KalmanConfig:
    """How one session filters its measurements."""

    mode: KalmanMode = "tuned"
    #: Variance of the white-noise acceleration, (m/s^2)^2 (``tuned``, without odometry).
    process_noise: float = 0.005
    #: Reject a fix when its squared Mahalanobis distance exceeds this (chi-square, 2 dof:
    #: 9.21 is the 99 % quantile).
    gate_chi2: float = 9.21
    #: Re-localise once this many rejected fixes agree with each other.
    reinit_after: int = 2
    #: Re-localise at a single rejected fix whose squared Mahalanobis distance from the track,
    #: under the fix's own covariance, exceeds this: beyond any distance the default bundles'
    #: fixes reached from the truth, short of what a kidnapping by 1 m gives
    #: (docs/decisions/002-filter-tuning.md).
    jump_chi2: float = 200.0
    #: Initial velocity standard deviation, m/s, when the filter starts from a measurement.
    initial_speed_std: float = 1.0
    #: After a silence longer than this (s) the prediction means nothing: restart at the frame.
    max_gap_s: float = 60.0


@dataclass(frozen=True)
class FilterTuning:
    """The tuned filter's fixed choices: the unicycle's process noise and the kidnapping test."""

    #: Linear acceleration variance, (m/s^2)^2.
    accel_var: float = 0.05
    #: Angular acceleration variance, (rad/s^2)^2.
    alpha_var: float = 4.0
    #: Heading variance, rad^2, when the heading is not known (uniform on the circle).
    unknown_heading_var: float = math.pi**2 / 3
    #: Prior variance of the wheel scale (true over assumed wheel radius): 1.5 % sigma, the
    #: order of a datasheet's radius against a real wheel's; a wider prior lets correlated fix
    #: errors pull the scale about (docs/decisions/002-filter-tuning.md).
    scale_prior_var: float = 0.015**2
    #: Random walk of the wheel scale, 1/s (it changes slowly: load, wear, floor).
    scale_var: float = 1e-6
    #: Chi-square threshold of the kidnapping test's group comparisons (2 dof; 99.99 %).
    kidnap_chi2: float = 18.42
    #: A fix's errors are correlated from frame to frame (the model errs alike at nearby
    #: places), so consecutive fixes carry less information than independent ones: the update
    #: weighs them with this multiple of their covariance. The gate and the kidnapping test,
    #: which judge one fix or a few, use the covariance itself.
    fix_covariance_scale: float = 8.0
    #: The same for a unicycle track (one that has the robot's odometry): between fixes it
    #: dead-reckons, drifting with the wheels' slip and the heading's error, so its newer fixes are
    #: worth more to it (docs/decisions/002-filter-tuning.md).
    odometry_fix_covariance_scale: float = 4.0
    #: Heading hypotheses, evenly spread on the circle, a unicycle track starts with when
    #: nothing tells its heading (after a re-localisation, or a start without one): a bank of
    #: EKFs driven by the same odometry, weighed by how well each explains the fixes.
    heading_hypotheses: int = 12
    #: The bank becomes one track once the heading's variance across it (and within each
    #: hypothesis) is below this, rad^2 (10 degrees).
    heading_resolved_var: float = math.radians(10.0) ** 2
    #: The share of an independent fix's evidence one fix brings when it weighs the heading
    #: hypotheses (its likelihood raised to this power): the fixes err alike for several
    #: frames, and a bank that counts each as independent settles on a run of them
    #: (docs/decisions/002-filter-tuning.md).
    heading_evidence: float = 0.25
    #: After an odometry track re-localises, the track it left is kept, dead-reckoned on the
    #: same odometry, for this many fixes: two noisy fixes that err alike can pass for a
    #: kidnapping, and the fixes that follow tell which track explains them.
    revert_fixes: int = 8
    #: The log-likelihood ratio of those fixes (Student-t, under the covariance the update weighs
    #: them with) beyond which the filter goes back to the track it left: low enough to take back
    #: false re-localisations, high enough to keep every real kidnapping
    #: (docs/decisions/002-filter-tuning.md).
    revert_llr: float = 2.0
    #: The twist's stated variances are taken as this many times theirs: a wheel's slip persists
    #: over many odometry messages (1 s in the simulator, 12 messages), while the filter treats each
    #: twist as independent and would trust the dead-reckoned track too long
    #: (docs/decisions/002-filter-tuning.md).
    odometry_variance_scale: float = 4.0


@dataclass(frozen=True)
class ParticleTuning:
    """The ``mcl`` mode's fixed choices (:mod:`service.tracking.mcl`). It also takes the fix
    covariance multiples, the odometry's variance multiple, the wheel scale's prior and walk and
    the resolved heading's variance from :class:`FilterTuning`."""

    #: Particles in the cloud: one fix must cost at most 500 us on one core
    #: (``benchmarks/bench_mcl.py``).
    particles: int = 500
    #: The generator's seed of a cloud drawn for the first time; its state then travels with
    #: the session, so the same frames give the same answers.
    seed: int = 0
    #: A fix's likelihood is a Gaussian under its (scaled) covariance plus this floor, relative
    #: to the Gaussian's peak: the density at a squared distance of 18.42 (chi-square 2 dof,
    #: 99.99 %), so a fix farther than that from every particle leaves the weights alone.
    outlier_chi2: float = 18.42
    #: Augmented MCL's smoothing rates of the mean likelihood: the short and the long average.
    short_rate: float = 0.5
    long_rate: float = 0.05
    #: Particles are injected around the fix once the short average falls below this share of
    #: the long one (a lone outlier halves it at most, a kidnapping keeps it falling), the share
    #: of the cloud injected growing from 0 there to at most ``max_injected``.
    inject_below: float = 0.5
    max_injected: float = 0.5
    #: Resample (low-variance) when the effective sample size falls below this share of it.
    resample_ess: float = 0.5
    #: Points of the cloud the answer carries for the live map.
    cloud_points: int = 64


@dataclass(frozen=True)
class AdaptiveTuning:
    """The ``adaptive`` mode's fixed choices (:mod:`service.tracking.adaptive`): the windows and
    bounds of its online estimates, and what it assumes of the model when nothing states it."""

    #: How long (s) a model's fix errors stay alike along a route: consecutive fixes closer in
    #: time than this err together, and the update weighs them as the fewer independent fixes
    #: they are worth.
    correlation_s: float = 1.0
    #: The fix interval (s) assumed before a session's second fix tells it.
    interval_s: float = 0.25
    #: Fixes the estimate of the fixes' covariance scale averages over (its forgetting window).
    r_window: int = 30
    r_scale_min: float = 0.1
    r_scale_max: float = 100.0
    #: How many fixes the process noise's estimate takes to follow the innovations: few, so
    #: that a turn raises it within a few fixes.
    q_window: int = 5
    #: Bounds of the estimated white-noise acceleration variance, (m/s^2)^2.
    q_min: float = 2e-3
    q_max: float = 1.0
