"""``hynn train / evaluate / export``: real runs on the tiny store, and clear errors."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from csi.bundle import BundleManifest
from csi.paper import TEST_MEAN_ERROR_MM
from csi.store import CsiStore
from hynn.cli import main
from model_export.bundle.export import verify_bundle


@pytest.mark.slow  # trains, or synthesises a store
def test_train_writes_a_bundle(tiny_store: CsiStore, tmp_path: Path) -> None:
    argv = ["train", "--data", str(tiny_store.path), "--antennas", "8", "--profile", "tiny"]
    argv += ["--epochs", "1", "--out", str(tmp_path), "--no-progress", "--no-int8"]
    assert main(argv) == 0
    m = verify_bundle(tmp_path / "ula-8")
    assert m.variants == {"fp32": "model.onnx"} and m.training["epochs_run"] == 1


def test_evaluate_reuses_the_bundle_and_writes_the_table(
    tiny_store: CsiStore, tiny_bundle: Path, tmp_path: Path
) -> None:
    out = tmp_path / "results"
    argv = ["evaluate", "--data", str(tiny_store.path), "--antennas", "8", "--profile", "tiny"]
    argv += ["--models", str(tiny_bundle.parent), "--out", str(out), "--splits", "random"]
    argv += ["--methods", "hynn", "knn", "--no-progress"]
    assert main(argv) == 0
    table = (out / "evaluation.md").read_text()
    paper_8 = TEST_MEAN_ERROR_MM[8]
    assert "| 8 |" in table and f"{paper_8:.2f}" in table and "REAL data" in table
    results = json.loads((out / "evaluation.json").read_text())["results"]
    by_method = {r["method"]: r for r in results}
    assert by_method["hynn"]["detail"]["source"] == str(tiny_bundle)
    expected = BundleManifest.load(tiny_bundle).test_metrics["fp32"]["mean_error_mm"]
    assert by_method["hynn"]["metrics"]["mean_error_mm"] == pytest.approx(expected)
    assert by_method["knn"]["detail"]["k"] >= 1
    assert (out / "cdf-random-8.png").stat().st_size > 0
    assert (out / "error-map-random-8-hynn.png").stat().st_size > 0


def test_evaluate_runs_the_likelihood_baseline_at_each_noise_level(
    tiny_store: CsiStore, tmp_path: Path
) -> None:
    out = tmp_path / "results"
    argv = ["evaluate", "--data", str(tiny_store.path), "--antennas", "8", "--splits", "random"]
    argv += ["--methods", "likelihood", "--noise", "none", "high", "--out", str(out)]
    assert main([*argv, "--no-progress", "--no-plots"]) == 0
    results = json.loads((out / "evaluation.json").read_text())["results"]
    assert [r["noise"] for r in results] == ["none", "high"]
    chosen = results[-1]["detail"]["validation_mean_error_mm"]
    assert set(chosen) == {"none", "high"} and all(len(v) == 7 for v in chosen.values())
    assert all(r["metrics"]["mean_error_mm"] > 0 for r in results)
    assert "noise-model likelihood" in (out / "evaluation.md").read_text()


def test_evaluate_scores_a_store_s_blocked_rows_apart(tmp_path: Path) -> None:
    """A store with people in it: each method is also scored on its test positions' blocked
    rows, a table of their own, where the line of sight's loss costs k-NN accuracy."""
    from csi.geometry import grid_positions_mm
    from csi.synthesis import synthesise_store

    store = synthesise_store(
        tmp_path / "people", positions_mm=grid_positions_mm(50.0), blockage_share=0.5
    )
    out = tmp_path / "results"
    argv = ["evaluate", "--data", str(store.path), "--antennas", "8", "--splits", "random"]
    assert main([*argv, "--methods", "knn", "--out", str(out), "--no-progress", "--no-plots"]) == 0
    results = json.loads((out / "evaluation.json").read_text())["results"]
    by_rows = {r["rows"]: r["metrics"] for r in results}
    assert set(by_rows) == {"clear", "blocked"}
    assert by_rows["blocked"]["n"] < by_rows["clear"]["n"]
    assert by_rows["blocked"]["mean_error_mm"] > by_rows["clear"]["mean_error_mm"]
    assert "blocked line of sight" in (out / "evaluation.md").read_text()


def test_evaluate_scores_a_bundle_of_the_clear_store_on_its_blocked_rows(
    tiny_store: CsiStore, tiny_bundle: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """``--clear-training``: the bundle trained on the store without people is reused on the
    store with them, on the same test rows (its clear figure is its manifest's), and its blocked
    rows are scored too; k-NN, fitted on the same clear rows, agrees with the clear store's."""
    from csi.synthesis import synthesise_store
    from model_export.evaluate.evaluation import _matching_bundle
    from model_export.train.prepare import prepare

    people = synthesise_store(tmp_path / "people", pitch_mm=50.0, seed=0, blockage_share=0.5)
    argv = ["evaluate", "--antennas", "8", "--profile", "tiny", "--splits", "random"]
    argv += ["--models", str(tiny_bundle.parent), "--methods", "hynn", "knn", "--no-progress"]
    argv += ["--no-plots"]

    def run(store: Path, out: Path, *extra: str) -> dict[tuple[str, str], dict]:
        assert main([*argv, "--data", str(store), "--out", str(out), *extra]) == 0
        results = json.loads((out / "evaluation.json").read_text())["results"]
        return {(r["method"], r["rows"]): r for r in results}

    blocked = run(people.path, tmp_path / "blocked", "--clear-training")
    clear = run(tiny_store.path, tmp_path / "clear")
    assert blocked["hynn", "clear"]["detail"]["source"] == str(tiny_bundle)
    expected = BundleManifest.load(tiny_bundle).test_metrics["fp32"]["mean_error_mm"]
    assert blocked["hynn", "clear"]["metrics"]["mean_error_mm"] == pytest.approx(expected)
    assert blocked["knn", "clear"]["metrics"] == clear["knn", "clear"]["metrics"]
    assert blocked["hynn", "blocked"]["metrics"]["n"] == blocked["knn", "blocked"]["metrics"]["n"]
    knn_blocked = blocked["knn", "blocked"]["metrics"]["mean_error_mm"]
    assert knn_blocked > blocked["knn", "clear"]["metrics"]["mean_error_mm"]
    # without the option the store's training rows hold people, and the bundle does not fit it
    with_people = prepare(people, 8, split="random", seed=0)
    assert _matching_bundle(tiny_bundle.parent, with_people, 0, "tiny", ()) is None
    assert main([*argv, "--data", str(tiny_store.path), "--clear-training"]) == 2
    assert "not a store with people in it" in capsys.readouterr().err


def test_export_rebuilds_and_verifies(tiny_bundle: Path, tmp_path: Path) -> None:
    out = tmp_path / "re"
    assert main(["export", str(tiny_bundle), "--out", str(out)]) == 0
    m = verify_bundle(out)
    assert m.training["reexport"]["parity_max_diff_mm"] <= 0.1
    assert set(m.variants) == {"fp32", "int8"}


@pytest.mark.parametrize(
    "argv",
    [
        ["train", "--data", "/nonexistent/store", "--antennas", "8"],
        ["evaluate", "--data", "/nonexistent/store"],
        ["export", "/nonexistent/bundle"],
    ],
)
def test_bad_input_exits_2_with_a_message(
    argv: list[str], capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(argv) == 2
    assert "error:" in capsys.readouterr().err


def test_bad_epochs_exit_2(tiny_store: CsiStore, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["train", "--data", str(tiny_store.path), "--epochs", "0"]) == 2
    assert "--epochs" in capsys.readouterr().err
