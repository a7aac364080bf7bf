"""``hynn evaluate``: every method on the same splits, one table, plots and a JSON of it all.

Methods: the HyNN (from a bundle of ``hynn train`` when one matches the split, else trained
here), k-NN fingerprinting, and each branch of the HyNN alone. The paper's HyNN figures sit
beside ours, marked as what they are: measured on the real dataset, random split.
"""

from __future__ import annotations

import json
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from tqdm.auto import tqdm

from csi.bundle import BundleManifest
from csi.features import FeatureLayout
from csi.paper import TEST_MEAN_ERROR_MM
from csi.store import CsiStore
from model_export.baselines import KnnRegressor
from model_export.data import SplitName
from model_export.export import ort_predict, ort_session
from model_export.metrics import localisation_metrics, plot_error_cdf, plot_error_map
from model_export.pipeline import (
    FP32_FILE,
    Prepared,
    bundle_name,
    predict_mm,
    prepare,
    raw_features,
    train_model,
)
from model_export.training import TrainConfig

METHODS = ("hynn", "knn", "mlp", "cnn")
METHOD_TITLES = {"hynn": "HyNN", "knn": "k-NN", "mlp": "MLP only", "cnn": "CNN only"}


@dataclass
class MethodResult:
    method: str
    split: str
    n_antennas: int
    metrics: dict[str, float]
    seconds: float
    detail: dict[str, Any] = field(default_factory=dict)
    errors: np.ndarray = field(default_factory=lambda: np.zeros(0), repr=False)


def _matching_bundle(models_dir: Path | None, prep: Prepared, seed: int) -> Path | None:
    if models_dir is None:
        return None
    bundle = models_dir / bundle_name(prep.store.array, prep.n_antennas)
    if not (bundle / "manifest.json").is_file():
        return None
    m = BundleManifest.load(bundle)
    t = m.training
    same = (
        t.get("split", {}).get("name") == prep.split.name
        and t.get("seed") == seed
        and m.feature_layout == prep.layout
        and t.get("store", {}).get("manifest") == prep.store.manifest
    )
    return bundle if same else None


def run_method(
    method: str,
    prep: Prepared,
    *,
    profile: str,
    config: TrainConfig,
    models_dir: Path | None = None,
) -> MethodResult:
    """Fit (or load) one method on ``prep``'s train/val rows and score it on its test rows."""
    test = prep.split.test
    truth = prep.xy_mm[test]
    start = time.perf_counter()
    detail: dict[str, Any] = {}
    if method == "knn":
        knn = KnnRegressor().fit(prep.x[prep.split.train], prep.xy_mm[prep.split.train])
        detail["validation_mean_error_mm"] = knn.select(
            prep.x[prep.split.val], prep.xy_mm[prep.split.val]
        )
        detail.update(k=knn.k, weighted=knn.weighted)
        pred = knn.predict(prep.x[test])
    elif method in ("hynn", "mlp", "cnn"):
        bundle = _matching_bundle(models_dir, prep, config.seed) if method == "hynn" else None
        if bundle is not None:
            detail["source"] = str(bundle)
            pred = ort_predict(ort_session(bundle / FP32_FILE), raw_features(prep, test))
            train_s = BundleManifest.load(bundle).training.get("timings_s", {}).get("train")
            detail["train_seconds"] = train_s
        else:
            branches = {"hynn": "hybrid", "mlp": "mlp", "cnn": "cnn"}[method]
            model, result = train_model(prep, profile, config, branches)  # type: ignore[arg-type]
            detail.update(
                source="trained here",
                profile=profile,
                best_epoch=result.best_epoch,
                epochs_run=result.epochs_run,
                train_seconds=result.seconds,
            )
            pred = predict_mm(model, prep.x[test])
    else:
        raise ValueError(f"unknown method {method!r}; expected one of {', '.join(METHODS)}")
    errors = np.linalg.norm(pred - truth, axis=1)
    return MethodResult(
        method=method,
        split=prep.split.name,
        n_antennas=prep.n_antennas,
        metrics=localisation_metrics(pred, truth),
        seconds=time.perf_counter() - start,
        detail=detail,
        errors=errors,
    )


def markdown_table(results: Sequence[MethodResult], store: CsiStore) -> str:
    """Mean error (mm) per antenna count x method, one table per split."""
    methods = [m for m in METHODS if any(r.method == m for r in results)]
    lines = [
        f"Mean Euclidean error on the test split (mm); store `{store.path.name}` "
        f"({store.manifest.get('source', '?')}, {len(store)} positions).",
        "",
    ]
    for split in dict.fromkeys(r.split for r in results):
        lines.append(f"### {split} split")
        lines.append("")
        header = ["antennas", *(METHOD_TITLES[m] for m in methods)]
        if split == "random":
            header.append("paper HyNN (REAL data, random split)")
        lines.append("| " + " | ".join(header) + " |")
        lines.append("|" + "---|" * len(header))
        counts = sorted({r.n_antennas for r in results if r.split == split})
        for a in counts:
            row = [str(a)]
            for m in methods:
                hit = [r for r in results if (r.split, r.n_antennas, r.method) == (split, a, m)]
                row.append(f"{hit[0].metrics['mean_error_mm']:.1f}" if hit else "-")
            if split == "random":
                row.append(f"{TEST_MEAN_ERROR_MM[a]:.2f}" if a in TEST_MEAN_ERROR_MM else "-")
            lines.append("| " + " | ".join(row) + " |")
        lines.append("")
    return "\n".join(lines)


def evaluate(
    store: CsiStore,
    antennas: Sequence[int],
    out_dir: Path,
    *,
    splits: Sequence[SplitName] = ("random", "spatial"),
    methods: Sequence[str] = METHODS,
    profile: str = "compact",
    models_dir: Path | None = None,
    config: TrainConfig | None = None,
    layout: FeatureLayout = "polar",
    plots: bool = True,
) -> list[MethodResult]:
    """Run every method x split x antenna count; write ``evaluation.md``/``.json`` and plots."""
    config = config or TrainConfig()
    out_dir.mkdir(parents=True, exist_ok=True)
    results: list[MethodResult] = []
    jobs = [(s, a) for s in splits for a in antennas]
    for split, n_antennas in tqdm(jobs, desc="evaluate", disable=not config.progress):
        prep = prepare(store, n_antennas, split=split, seed=config.seed, layout=layout)
        here = [
            run_method(m, prep, profile=profile, config=config, models_dir=models_dir)
            for m in methods
        ]
        results.extend(here)
        if plots:
            tag = f"{split}-{n_antennas}"
            plot_error_cdf(
                {METHOD_TITLES[r.method]: r.errors for r in here},
                out_dir / f"cdf-{tag}.png",
                f"{n_antennas} antennas, {split} split",
            )
            for r in here:
                if r.method == "hynn":
                    plot_error_map(
                        prep.xy_mm[prep.split.test],
                        r.errors,
                        out_dir / f"error-map-{tag}-hynn.png",
                        f"HyNN error, {n_antennas} antennas, {split} split",
                    )
        del prep
        _write(results, store, out_dir, profile)
    return results


def _write(results: Sequence[MethodResult], store: CsiStore, out_dir: Path, profile: str) -> None:
    (out_dir / "evaluation.md").write_text(markdown_table(results, store) + "\n")
    payload = {
        "store": {"path": str(store.path), "manifest": store.manifest},
        "profile": profile,
        "paper_hynn_mm_real_data_random_split": TEST_MEAN_ERROR_MM,
        "results": [
            {
                "method": r.method,
                "split": r.split,
                "n_antennas": r.n_antennas,
                "metrics": r.metrics,
                "seconds": r.seconds,
                "detail": r.detail,
            }
            for r in results
        ],
    }
    (out_dir / "evaluation.json").write_text(json.dumps(payload, indent=2) + "\n")
