import json

import numpy as np
import pytest

from csi.bundle import BundleError, BundleManifest
from csi.features import to_features
from csi.store import MANIFEST_FILE, CsiStore, StoreError
from csi.tidy import header, import_tidy_csv, read_tidy_csv, write_tidy_csv
from hynn.cli import main


@pytest.fixture(scope="module")
def small_store(tmp_path_factory):
    """A 100 mm grid store made through the CLI, as a user would."""
    out = tmp_path_factory.mktemp("cli") / "ula-100mm"
    assert main(["data", "synth", "--grid-mm", "100", "--out", str(out)]) == 0
    return CsiStore.open(out)


def test_csv_round_trip_through_the_cli(small_store, tmp_path, capsys):
    csv = tmp_path / "ULA_8.csv"
    assert (
        main(["data", "export-csv", str(small_store.path), "--antennas", "8", "--out", str(csv)])
        == 0
    )
    with open(csv) as f:
        assert f.readline().strip().split(",") == header(8)
    assert main(["data", "import-csv", str(csv), "--out", str(tmp_path / "back")]) == 0
    back = CsiStore.open(tmp_path / "back")
    assert back.antenna_indices == tuple(range(28, 36))
    np.testing.assert_array_equal(back.xy_mm, small_store.xy_mm)
    # The features read back are those written, to float32 precision.
    np.testing.assert_allclose(
        back.features(slice(None), 8), small_store.features(slice(None), 8), atol=2e-6
    )
    features, positions = read_tidy_csv(csv)
    np.testing.assert_array_equal(features, small_store.features(slice(None), 8))
    np.testing.assert_array_equal(positions, small_store.xy_mm.astype(np.float32))


def test_stats_command_prints_the_realism_table(small_store, capsys):
    assert main(["data", "stats", str(small_store.path)]) == 0
    out = capsys.readouterr().out
    assert "| modulus mean |" in out and "| corr 5 mm |" in out and "0.501" in out


def test_cli_errors_are_clear(tmp_path, capsys):
    assert main(["data", "stats", str(tmp_path / "missing")]) == 2
    assert "no CSI store at" in capsys.readouterr().err
    bad = tmp_path / "bad.csv"
    bad.write_text("A1S1Mod,PositionX,PositionY\n1,2,3\n")
    assert main(["data", "import-csv", str(bad), "--out", str(tmp_path / "x")]) == 2
    assert "not a tidy CSI table" in capsys.readouterr().err


def test_csv_with_bad_values_names_the_line(small_store, tmp_path):
    csv = tmp_path / "t.csv"
    write_tidy_csv(csv, small_store, 8)
    lines = csv.read_text().splitlines()
    lines[3] = lines[3].replace(lines[3].split(",")[5], "nan", 1)
    csv.write_text("\n".join(lines) + "\n")
    with pytest.raises(StoreError, match="line 4: NaN"):
        import_tidy_csv(csv, tmp_path / "s")
    renamed = csv.read_text().replace("A1S2Mod", "A1S2Amp", 1)
    csv.write_text(renamed)
    with pytest.raises(StoreError, match="column 3 is 'A1S2Amp', expected 'A1S2Mod'"):
        read_tidy_csv(csv)


def _bundle(tmp_path):
    (tmp_path / "model.onnx").write_bytes(b"graph bytes")
    m = BundleManifest(
        model_id="ula-8-test",
        array="ULA",
        antenna_indices=list(range(28, 36)),
        feature_layout="polar",
        validation_error_covariance_mm2=[[100.0, 0.0], [0.0, 90.0]],
        variants={"fp32": "model.onnx"},
    )
    m.write(tmp_path)
    return m


def test_bundle_manifest_round_trip_and_checks(tmp_path):
    m = _bundle(tmp_path)
    loaded = BundleManifest.load(tmp_path)
    assert loaded == m and loaded.n_features == 1600
    (tmp_path / "model.onnx").write_bytes(b"tampered")
    with pytest.raises(BundleError, match="sha256 does not match"):
        BundleManifest.load(tmp_path)
    raw = json.loads((tmp_path / MANIFEST_FILE).read_text())
    raw["antenna_indices"] = list(range(8))
    (tmp_path / MANIFEST_FILE).write_text(json.dumps(raw))
    with pytest.raises(BundleError, match="not the paper's ULA subset"):
        BundleManifest.load(tmp_path, verify=False)
    with pytest.raises(BundleError, match="not a model bundle"):
        BundleManifest.load(tmp_path / "elsewhere")


def test_store_features_match_the_feature_module(small_store):
    np.testing.assert_array_equal(
        small_store.features([0, 5], 16), to_features(small_store.csi[[0, 5]][:, 24:40])
    )


def test_synth_furnishes_the_site_with_a_cabinet_standing_for_good(small_store, tmp_path, capsys):
    """--furniture puts a blocker in the room for every row: the manifest's generator lists it,
    the frames behind it lose power against the unfurnished store's, and a blocker without a
    width is a clear error."""
    area = [-1437.0, -187.0, 2779.0, 4029.0]  # the back-left square, behind TC2's cabinet
    out = tmp_path / "furnished"
    args = ["data", "synth", "--grid-mm", "100", "--out", str(out), "--area", *map(str, area)]
    assert main([*args, "--furniture", "-0.75", "2.4", "0.6", "1.9"]) == 0
    furnished = CsiStore.open(out)
    assert furnished.manifest["generator"]["blockers"] == [[-0.75, 2.4, 0.6, 1.9]]
    assert "blockers" not in small_store.manifest["generator"]
    xy = small_store.xy_mm
    inside = (xy[:, 0] >= area[0]) & (xy[:, 0] <= area[1]) & (xy[:, 1] >= area[2])
    inside &= xy[:, 1] <= area[3]
    np.testing.assert_array_equal(furnished.xy_mm, xy[inside])
    power = (np.abs(furnished.frames(slice(None))) ** 2).mean(axis=(1, 2))
    before = (np.abs(small_store.frames(np.flatnonzero(inside))) ** 2).mean(axis=(1, 2))
    assert np.median(power / before) < 0.97 and np.mean(power < before) > 0.5
    bad = ["data", "synth", "--grid-mm", "100", "--out", str(tmp_path / "bad")]
    assert main([*bad, "--furniture", "0", "1", "0", "1.8"]) == 2
    assert "positive width and height" in capsys.readouterr().err


def test_synth_keeps_the_area_asked_for(small_store, tmp_path, capsys):
    """--area keeps the grid's positions inside the box, the same CSI there as the whole grid's
    store, and says so in the store's manifest; a box with no position is a clear error."""
    area = [-1437.0, -187.0, 2779.0, 4029.0]  # the dataset's back-left square
    out = tmp_path / "square"
    args = ["data", "synth", "--grid-mm", "100", "--out", str(out), "--area", *map(str, area)]
    assert main(args) == 0
    square = CsiStore.open(out)
    xy = small_store.xy_mm
    inside = (xy[:, 0] >= area[0]) & (xy[:, 0] <= area[1]) & (xy[:, 1] >= area[2])
    inside &= xy[:, 1] <= area[3]
    assert 0 < len(square) == inside.sum() < len(small_store)
    np.testing.assert_array_equal(square.xy_mm, xy[inside])
    assert square.manifest["grid"]["area_mm"] == area
    empty = ["data", "synth", "--grid-mm", "100", "--out", str(tmp_path / "none")]
    assert main([*empty, "--area", "5000", "6000", "0", "100"]) == 2
    assert "no grid position lies inside" in capsys.readouterr().err
    assert main([*empty, "--area", "0", "-1", "0", "100"]) == 2
