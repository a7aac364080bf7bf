"""Calibration of the std head: Gaussian shares of the 1- and 2-sigma ellipses."""

from __future__ import annotations

import numpy as np

from model_export.uncertainty import EXPECTED_COVERAGE, calibration_factor, ellipse_coverage


def test_expected_shares_of_a_2d_gaussian() -> None:
    assert abs(EXPECTED_COVERAGE[1] - 0.3935) < 1e-4 and abs(EXPECTED_COVERAGE[2] - 0.8647) < 1e-4


def test_coverage_of_well_and_badly_scaled_stds() -> None:
    rng = np.random.default_rng(0)
    std = rng.uniform(10.0, 100.0, (20000, 2))
    truth = rng.normal(0.0, std)
    good = ellipse_coverage(np.zeros_like(truth), std, truth)
    assert abs(good["within_1_sigma"] - EXPECTED_COVERAGE[1]) < 0.02
    assert abs(good["within_2_sigma"] - EXPECTED_COVERAGE[2]) < 0.02
    half = ellipse_coverage(np.zeros_like(truth), std / 2, truth)
    assert half["within_1_sigma"] < 0.2


def test_calibration_factor_undoes_a_wrong_scale() -> None:
    rng = np.random.default_rng(1)
    residual = rng.normal(0.0, 1.0, (20000, 2))
    m = np.sqrt(((residual / 0.25) ** 2).sum(axis=1))  # stds four times too small
    assert abs(calibration_factor(m) - 4.0) < 0.15
