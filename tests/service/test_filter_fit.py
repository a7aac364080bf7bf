"""A session's fit: how far its fixes err against what they state, told in every answer (the
share of fixes outside their stated 95 % ellipse, and a misfit verdict past one half), the
verdict a bundle gets from ``hynn site-check`` on a survey, here from the session's own frames.
A model that does not fit is reported, not followed from jump to jump."""

from __future__ import annotations

import math

import numpy as np
import pytest

from service.tracking.config import KalmanConfig
from service.tracking.filter import TrackFilter
from service.tracking.fixes import CHI2_95, FIT_MIN_FIXES, misfitting, outside_share
from service.tracking.state import StepResult

DT = 0.172  # a fix every other simulator step
SPEED = 0.06  # m/s
STATED_M = 0.05  # the fixes' stated 1-sigma per axis


def _session(
    error_m: float, fixes: int, seed: int, bias_m: tuple[float, float] = (0.0, 0.0)
) -> tuple[TrackFilter, list[StepResult]]:
    """A robot on a straight line; its fixes err ``error_m`` per axis (plus ``bias_m``, the
    same for all) while stating ``STATED_M``."""
    rng = np.random.default_rng(seed)
    f = TrackFilter(KalmanConfig(initial_speed_std=0.1), STATED_M**2 * np.eye(2))
    steps = []
    for k in range(fixes):
        truth = np.array([-1.3 + SPEED * DT * k, 3.2])
        z = truth + np.asarray(bias_m) + rng.normal(0.0, error_m, 2)
        steps.append(f.step(z, k * DT))
    return f, steps


def test_the_share_outside_follows_the_errors_covariance() -> None:
    assert outside_share([1.0] * (FIT_MIN_FIXES - 1)) is None  # too few to tell
    assert outside_share([0.2] * FIT_MIN_FIXES) == pytest.approx(0.05)  # as stated: 5 %
    k = CHI2_95 / (2 * math.log(2))  # the errors' covariance that leaves half inside
    assert outside_share([k] * 12) == pytest.approx(0.5)
    assert misfitting(outside_share([1.1 * k] * 12)) is True
    assert misfitting(outside_share([0.9 * k] * 12)) is False
    assert misfitting(None) is None


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_fixes_as_good_as_they_state_fit(seed: int) -> None:
    _, steps = _session(STATED_M, 120, seed)
    assert all(s.fixes_outside is None for s in steps[:FIT_MIN_FIXES])
    shares = [s.fixes_outside for s in steps[FIT_MIN_FIXES + 1 :]]
    assert all(s is not None for s in shares)
    assert not any(misfitting(s) for s in shares)
    assert float(np.median([s for s in shares if s is not None])) < 0.2


@pytest.mark.parametrize("seed", [0, 1, 2, 3, 4, 5])
def test_fixes_ten_times_worse_than_stated_are_a_misfit_and_are_not_jumped_to(
    seed: int,
) -> None:
    """The default bundle on the real survey: errors of metres while stating centimetres."""
    f, steps = _session(10 * STATED_M, 120, seed, bias_m=(0.8, -0.5))
    verdicts = [misfitting(s.fixes_outside) for s in steps[2 * FIT_MIN_FIXES :]]
    assert all(verdicts), verdicts
    assert f.state.fit and len(f.state.fit) <= 12
    # once the misfit shows, the fixes are weighed by how far they err, not jumped to (the
    # first few, before it shows, may re-localise)
    assert not any(s.reinitialised for s in steps[2 * FIT_MIN_FIXES :])


def test_the_fit_outlives_a_reset() -> None:
    f, steps = _session(10 * STATED_M, 40, seed=3)
    assert misfitting(steps[-1].fixes_outside)
    f.set_pose([0.0, 3.0], t=40 * DT)  # the user moved the robot: the model still misfits
    step = f.step(np.array([0.4, 3.6]), 41 * DT)
    assert misfitting(step.fixes_outside)


def test_the_paper_filter_states_no_fit() -> None:
    f = TrackFilter(KalmanConfig(mode="paper"), STATED_M**2 * np.eye(2))
    rng = np.random.default_rng(0)
    steps = [f.step(np.array([1.0, 3.0]) + rng.normal(0, 0.5, 2), k * DT) for k in range(20)]
    assert all(s.fixes_outside is None for s in steps)
