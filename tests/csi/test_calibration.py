"""Site calibration: known offsets recovered from synthetic route frames; the real survey fits."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from csi.calibration import Calibration, Survey, calibrate, contiguous_folds, read_channel
from csi.channel import ChannelModel, ChannelParams
from csi.cli import row_range
from csi.geometry import antenna_indices
from csi.store import CsiStore, StoreError
from hynn.cli import main
from tests.conftest import SHARED, need

SURVEY_CSV = SHARED / "data" / "real-route-survey" / "TC1_ULA_8_survey.csv"
#: The surveyed stretch of the paper's TC1 route (mm).
ROUTE_START, ROUTE_END = np.array([-1357.0, 3944.0]), np.array([-842.0, 3459.0])
ELEMENTS = antenna_indices("ULA", 8)


def _calibrate(survey: Survey) -> Calibration:
    """A small candidate grid for the tests (the true height and room scale among them)."""
    return calibrate(survey, heights_m=(0.4, 0.5, 0.7), room_scales=(0.0, 1.0))


def _route(n: int = 58) -> np.ndarray:
    return ROUTE_START + np.linspace(0.0, 1.0, n)[:, None] * (ROUTE_END - ROUTE_START)


def _site(seed: int = 7) -> ChannelParams:
    """The generator's room with other element offsets and delay: a site to recover."""
    rng = np.random.default_rng(seed)
    gains = tuple(
        (int(e), float(rng.normal(0.0, 2.0)), float(rng.uniform(-np.pi, np.pi))) for e in ELEMENTS
    )
    return ChannelParams(element_gains=gains, common_delay_s=-9.1e-9)


def _survey(params: ChannelParams, positions: np.ndarray, seed: int = 3) -> Survey:
    """Frames as the generator measures them (AWGN, 1/256 quantisation: the paper's 'none'
    noise), each with its own receiver phase."""
    rng = np.random.default_rng(seed)
    h = ChannelModel("ULA", params).csi(positions, rng)[:, list(ELEMENTS)]
    h = h * np.exp(1j * rng.uniform(-np.pi, np.pi, len(h)))[:, None, None]
    return Survey(h.astype(np.complex128), positions, ELEMENTS)


def _output_gains(params: ChannelParams) -> np.ndarray:
    """The complex gain of each surveyed element in the model's output (scale included)."""
    model = ChannelModel("ULA", params)
    return model.amplitude_scale * model._element_gain[list(ELEMENTS)]


@pytest.mark.slow  # trains, or synthesises a store
def test_recovers_known_element_gains_phases_and_delay_from_58_route_frames():
    truth = _site()
    cal = _calibrate(_survey(truth, _route()))

    ratio = cal.gains / _output_gains(truth)
    common = ratio / np.abs(ratio)
    common = np.sum(common) / abs(np.sum(common))  # the one phase no frame can see
    gain_error_db = 20 * np.log10(np.abs(ratio))
    phase_error = np.angle(ratio / common)
    assert np.abs(gain_error_db).max() < 0.5, gain_error_db
    assert np.abs(phase_error).max() < 0.05, phase_error
    assert cal.report["room_scale"] == 1.0 and cal.report["user_height_m"] == 0.5
    assert cal.report["common_delay_ns"] == pytest.approx(-9.1, abs=0.05)
    # What is left is the measurement's noise (25 dB SNR), on the frames and on held-out blocks.
    assert cal.report["fit"]["nmse_db"] < -20
    assert cal.report["cross_validation"]["nmse_db"] < -20


@pytest.mark.slow  # trains, or synthesises a store
def test_the_calibrated_channel_synthesises_the_site_beyond_the_survey():
    truth = _site(11)
    cal = _calibrate(_survey(truth, _route()))
    beyond = _route(20) + (ROUTE_END - ROUTE_START) * 1.2  # another 0.7 m along the line
    want = ChannelModel("ULA", truth).csi(beyond)[:, list(ELEMENTS)]
    got = ChannelModel("ULA", cal.params).csi(beyond)[:, list(ELEMENTS)]
    z = np.sum(np.conj(got) * want)
    residual = np.linalg.norm(want - got * z / abs(z)) / np.linalg.norm(want)
    assert residual < 0.03
    # The elements not surveyed keep the seed's offsets.
    other = [e for e in range(64) if e not in ELEMENTS]
    assert np.array_equal(
        ChannelModel("ULA", cal.params)._element_gain[other], ChannelModel()._element_gain[other]
    )


def test_a_room_the_survey_cannot_see_is_left_out_by_cross_validation():
    """Frames of a line-of-sight site: the generator's room only makes the held-out fit worse."""
    los = replace(_site(5), reflection_order=0, n_scatterers=0)
    cal = _calibrate(_survey(los, _route()))
    assert cal.report["room_scale"] == 0.0
    assert np.isfinite([c["cv"] for c in cal.report["candidates"]]).all()


def test_element_gains_round_trip_and_default_parameters_keep_their_dict():
    assert "element_gains" not in ChannelParams().to_dict()
    params = _site()
    back = ChannelParams.from_dict(json.loads(json.dumps(params.to_dict())))
    assert back == params
    assert hash(back) == hash(params)
    with pytest.raises(ValueError, match="element gain"):
        ChannelParams(element_gains=((64, 0.0, 0.0),))


@pytest.mark.slow  # trains, or synthesises a store
def test_calibrate_and_synth_from_the_command_line(tmp_path: Path, capsys):
    survey = _survey(_site(), _route())
    csv = tmp_path / "survey.csv"
    from csi.features import to_features

    table = np.concatenate([to_features(survey.csi), survey.positions_mm], axis=1)
    from csi.tidy import header

    csv.write_text(
        ",".join(header(8)) + "\n" + "\n".join(",".join(f"{v:.9g}" for v in r) for r in table)
    )
    channel = tmp_path / "site.json"
    rc = main(["data", "calibrate", str(csv), "--out", str(channel), "--fit-rows", "0:40"])
    out = capsys.readouterr().out
    assert rc == 0, out
    assert "per element" in out and "held-out blocks" in out
    assert "--area -1437 -187 2779 4029" in out  # TC1 runs in the back-left square
    array, params = read_channel(channel)
    assert array == "ULA" and len(params.element_gains) == 8
    store_dir = tmp_path / "site-store"
    rc = main(
        ["data", "synth", "--out", str(store_dir), "--grid-mm", "250", "--channel", str(channel)]
    )
    assert rc == 0
    store = CsiStore.open(store_dir)
    assert ChannelParams.from_dict(store.manifest["generator"]) == params
    want = ChannelModel("ULA", params).csi(store.positions_mm[:8])
    got = np.asarray(store.csi[:8])
    assert np.linalg.norm(got - want) / np.linalg.norm(want) < 0.1  # 25 dB of AWGN, quantised


def test_bad_inputs_are_clear_errors(tmp_path: Path, capsys):
    bad = tmp_path / "bad.json"
    bad.write_text('{"format": "something else"}')
    with pytest.raises(StoreError, match="not a calibrated channel"):
        read_channel(bad)
    rc = main(["data", "synth", "--out", str(tmp_path / "s"), "--channel", str(bad)])
    assert rc == 2 and "not a calibrated channel" in capsys.readouterr().err
    with pytest.raises(ValueError, match="START:STOP"):
        row_range("1-5", 58)
    with pytest.raises(ValueError, match="fewer than two"):
        row_range("57:", 58)
    assert row_range(":29", 58) == slice(None, 29)
    with pytest.raises(ValueError, match="folds"):
        contiguous_folds(10, 1)


@pytest.fixture
def real_survey() -> Path:
    """The real survey in ../shared."""
    need(SURVEY_CSV.is_file(), f"the real route survey ({SURVEY_CSV})")
    return SURVEY_CSV


@pytest.mark.slow  # trains, or synthesises a store
def test_calibrates_the_real_survey(real_survey: Path, tmp_path: Path, capsys):
    channel = tmp_path / "tc1.json"
    rc = main(["data", "calibrate", str(real_survey), "--out", str(channel), "--fit-rows", ":29"])
    out = capsys.readouterr().out
    assert rc == 0, out
    fit = json.loads(channel.read_text())["fit"]
    assert fit["survey"]["frames"] == 29 and fit["survey"]["elements"] == list(ELEMENTS)
    # The fitted line of sight explains most of the real frames' power, held-out blocks too.
    assert fit["fit"]["nmse"] < 0.6 and fit["cross_validation"]["nmse"] < 0.6
    assert len(fit["cross_validation"]["per_subcarrier_nmse_db"]) == 100
    assert np.isfinite(fit["element_gain_db"]).all()
    _, params = read_channel(channel)
    assert ChannelModel("ULA", params).csi(np.array([[-800.0, 3400.0]])).shape == (1, 64, 100)
