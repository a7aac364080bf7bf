"""The API's models: the Kalman options carry the filter's own defaults, field for field."""

from __future__ import annotations

from dataclasses import asdict

from service.kalman import KalmanConfig
from service.schemas import KalmanOptions


def test_kalman_options_default_to_the_filter_config() -> None:
    options = KalmanOptions()
    assert options.enabled is True
    assert options.model_dump(exclude={"enabled"}) == asdict(KalmanConfig())
    assert options.config() == KalmanConfig()


def test_kalman_options_round_trip_to_a_config() -> None:
    config = KalmanConfig(mode="paper", process_noise=0.1, gate_chi2=5.99, reinit_after=5)
    options = KalmanOptions.of(config, enabled=False)
    assert options.enabled is False and options.config() == config
