"""Adapting a bundle with a survey of another site: its error falls, the bundle stays whole."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from csi.bundle import BundleManifest
from csi.calibration import Survey
from csi.channel import ChannelModel, ChannelParams
from csi.store import CsiStore
from hynn.cli import main
from model_export.bundle.export import verify_bundle


def _other_site_survey(tiny_store: CsiStore, n: int = 24) -> Survey:
    """Frames of another site (other element offsets and scatterers) at store positions."""
    positions = np.asarray(tiny_store.positions_mm[:: len(tiny_store) // n][:n])
    h = ChannelModel("ULA", ChannelParams(environment_seed=99)).csi(
        positions, np.random.default_rng(0)
    )
    return Survey(h.astype(np.complex128), positions, tuple(range(64)))


def test_adapting_lowers_the_surveys_error_and_writes_a_whole_bundle(
    tiny_bundle: Path, tiny_store: CsiStore, tmp_path: Path
):
    from model_export.adapt import adapt_bundle

    survey = _other_site_survey(tiny_store)
    out = adapt_bundle(
        tiny_bundle, survey, tiny_store, tmp_path, steps=40, learning_rate=2e-3,
        survey_weight=0.9, int8=False,
    )  # fmt: skip
    manifest = verify_bundle(out)
    adapted = manifest.training["adapted"]
    assert adapted["survey_frames"] == len(survey.positions_mm)
    assert adapted["survey_error_mm_after"] < 0.8 * adapted["survey_error_mm_before"]
    assert (
        manifest.training["noise_expert"]
        == BundleManifest.load(tiny_bundle).training["noise_expert"]
    )
    assert "uncertainty" in manifest.test_metrics


def test_site_folds_scale_the_stated_error_to_the_error_on_unseen_survey_points(
    tiny_bundle: Path, tiny_store: CsiStore, tmp_path: Path
):
    """With contiguous blocks of another site's survey held out in turn, the bundle states a
    larger error than the synthetic rows' calibration, by the recorded factor, and no other
    output changes (the same fine-tune of the whole survey follows)."""
    from model_export.adapt import adapt_bundle
    from model_export.evaluate.site_check import check_site

    survey = _other_site_survey(tiny_store)
    kwargs = {"steps": 40, "learning_rate": 2e-3, "survey_weight": 0.9, "int8": False}
    plain = adapt_bundle(
        tiny_bundle, survey, tiny_store, tmp_path / "plain", site_folds=0, **kwargs
    )
    sited = adapt_bundle(tiny_bundle, survey, tiny_store, tmp_path / "sited", **kwargs)
    assert BundleManifest.load(plain).training["adapted"].get("site_cross_validation") is None
    site = BundleManifest.load(sited).training["adapted"]["site_cross_validation"]
    assert site["folds"] == 2 and len(site["block_error_mm"]) == 2
    assert site["mean_error_mm"] == pytest.approx(np.mean(site["block_error_mm"]))
    assert site["std_factor"] > 1.1  # another site: the synthetic calibration states too little
    a, b = check_site(plain, survey), check_site(sited, survey)
    assert a["mean_error_mm"] == pytest.approx(b["mean_error_mm"], rel=1e-5)
    np.testing.assert_allclose(
        np.asarray(b["median_stated_std_mm"]) / a["median_stated_std_mm"],
        site["std_factor"],
        rtol=1e-4,
    )
    with pytest.raises(ValueError, match="site_folds"):
        adapt_bundle(tiny_bundle, survey, tiny_store, tmp_path, site_folds=13, **kwargs)


def test_a_store_the_bundle_was_not_trained_on_is_refused(
    tiny_bundle: Path, tiny_store: CsiStore, tmp_path: Path, capsys
):
    other = tmp_path / "other-store"
    from csi.synthesis import synthesise_store

    synthesise_store(other, pitch_mm=400.0, seed=1)
    csv = tmp_path / "survey.csv"
    rc = main(["data", "export-csv", str(other), "--antennas", "8", "--out", str(csv)])
    assert rc == 0
    rc = main(
        ["adapt", str(tiny_bundle), "--survey", str(csv), "--data", str(other), "--out",
         str(tmp_path / "adapted")]
    )  # fmt: skip
    assert rc == 2
    assert "was not trained on the store" in capsys.readouterr().err
    with pytest.raises(ValueError, match="survey_weight"):
        from model_export.adapt import adapt_bundle

        adapt_bundle(tiny_bundle, _other_site_survey(tiny_store), tiny_store, tmp_path,
                     survey_weight=0.0)  # fmt: skip
