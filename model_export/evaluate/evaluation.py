"""``hynn evaluate``: every method on the same splits, one table, plots and a JSON of it all.

Methods: the HyNN (from a bundle of ``hynn train`` when one matches the split, else trained
here), k-NN fingerprinting, each branch of the HyNN alone, and the Bayes estimate under the
paper's noise model (told each test set's level: what a noisy frame still carries). The
paper's HyNN figures sit beside ours, marked as what they are: measured on the real dataset,
random split.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm.auto import tqdm

from csi.bundle import BundleManifest
from csi.features import FeatureLayout, convert_layout
from csi.noise import noise_fraction
from csi.paper import TEST_MEAN_ERROR_MM
from csi.store import MANIFEST_FILE, CsiStore
from model_export.bundle.export import FP32_FILE, ort_predict, ort_session
from model_export.defaults import DEFAULT_PROFILE
from model_export.evaluate.baselines import KnnRegressor, NoiseLikelihoodFingerprint
from model_export.evaluate.metrics import localisation_metrics, plot_error_cdf, plot_error_map
from model_export.nets.localiser import Localiser, LocaliserNet
from model_export.train.augment import modulus_range, noisy_rows
from model_export.train.build import build_model
from model_export.train.config import TrainConfig
from model_export.train.data import SplitName
from model_export.train.noise_expert import train_noise_expert
from model_export.train.prepare import Prepared, prepare
from model_export.train.training import predict_mm, train_model
from wire import bundle_name

METHODS = ("hynn", "knn", "mlp", "cnn", "likelihood")
METHOD_TITLES = {
    "hynn": "HyNN",
    "knn": "k-NN",
    "mlp": "MLP only",
    "cnn": "CNN only",
    "likelihood": "noise-model likelihood",
}


@dataclass
class MethodResult:
    method: str
    split: str
    n_antennas: int
    metrics: dict[str, float]
    seconds: float
    noise: str = "none"
    detail: dict[str, Any] = field(default_factory=dict)
    #: The test rows scored: ``clear`` ones, or the ``blocked`` rows of the test positions of a
    #: store with people in it (:func:`csi.synthesis.synthesise_store`).
    rows: str = "clear"
    errors: np.ndarray = field(default_factory=lambda: np.zeros(0), repr=False)


def _matching_bundle(
    models_dir: Path | None,
    prep: Prepared,
    seed: int,
    profile: str,
    noise_expert: Sequence[str],
) -> Path | None:
    if models_dir is None:
        return None
    bundle = models_dir / bundle_name(prep.store.array, prep.n_antennas)
    if not (bundle / MANIFEST_FILE).is_file():
        return None
    m = BundleManifest.load(bundle)
    t = m.training
    same = (
        t.get("split", {}).get("name") == prep.split.name
        and t.get("seed") == seed
        and t.get("profile", {}).get("name") == profile
        and m.feature_layout == prep.layout
        and t.get("store", {}).get("manifest") == prep.training_manifest
        and t.get("noise_expert", {}).get("levels", []) == list(noise_expert)
    )
    return bundle if same else None


@torch.no_grad()
def model_inputs(model: LocaliserNet, raw: np.ndarray, batch: int = 1024) -> np.ndarray:
    """What the model's dense branch reads, for k-NN: the baseline sees the model's inputs."""
    model.eval()
    return np.concatenate(
        [
            model.dense_inputs(torch.from_numpy(np.ascontiguousarray(raw[i : i + batch]))).numpy()
            for i in range(0, len(raw), batch)
        ]
    )


def run_method(
    method: str,
    prep: Prepared,
    test_features: dict[tuple[str, str], np.ndarray],
    *,
    profile: str,
    config: TrainConfig,
    models_dir: Path | None = None,
    noise_expert: Sequence[str] = (),
) -> list[MethodResult]:
    """Fit (or load) one method on ``prep``'s train/val rows; score it on each noisy test set.

    ``test_features``: (noise level, ``clear`` or ``blocked``) -> raw features of those test
    rows at that level (:func:`test_sets`). The HyNN
    gets a noise expert on ``noise_expert`` levels, as ``hynn train`` gives it; the one-branch
    ablations (``mlp``, ``cnn``) are single networks.
    """
    start = time.perf_counter()
    detail: dict[str, Any] = {}
    predict: Predictor
    if method == "knn":
        predict = _knn(prep, profile, config.seed, detail)
    elif method == "likelihood":
        predict = _likelihood(prep, detail)
    elif method in ("hynn", "mlp", "cnn"):
        bundle = (
            _matching_bundle(models_dir, prep, config.seed, profile, noise_expert)
            if method == "hynn"
            else None
        )
        if bundle is not None:
            predict = _bundle(bundle, detail)
        else:
            experts = noise_expert if method == "hynn" else ()
            predict = _network(prep, method, profile, config, experts, detail)
    else:
        raise ValueError(f"unknown method {method!r}; expected one of {', '.join(METHODS)}")
    fit_s = time.perf_counter() - start
    results = []
    for (level, rows), raw in test_features.items():
        t0 = time.perf_counter()
        pred = predict(raw, level)
        truth = prep.xy_mm[prep.split.test_blocked if rows == "blocked" else prep.split.test]
        results.append(
            MethodResult(
                method=method,
                split=prep.split.name,
                n_antennas=prep.n_antennas,
                metrics=localisation_metrics(pred, truth),
                seconds=fit_s + time.perf_counter() - t0,
                noise=level,
                detail=detail,
                errors=np.linalg.norm(pred - truth, axis=1),
                rows=rows,
            )
        )
    return results


#: Raw test rows and their noise level -> positions (mm).
Predictor = Callable[[np.ndarray, str], np.ndarray]


def _knn(prep: Prepared, profile: str, seed: int, detail: dict[str, Any]) -> Predictor:
    """k-NN on the dense inputs of ``profile``, its k chosen on the validation rows."""
    inputs = build_model(prep, profile, "mlp", seed)
    train, val = prep.split.train, prep.split.val
    knn = KnnRegressor().fit(model_inputs(inputs, prep.x[train]), prep.xy_mm[train])
    detail["validation_mean_error_mm"] = knn.select(
        model_inputs(inputs, prep.x[val]), prep.xy_mm[val]
    )
    detail.update(k=knn.k, weighted=knn.weighted, inputs=f"{profile} dense inputs")

    def predict(raw: np.ndarray, level: str) -> np.ndarray:
        return knn.predict(model_inputs(inputs, raw))

    return predict


def _likelihood(prep: Prepared, detail: dict[str, Any]) -> Predictor:
    """The Bayes estimate under the paper's noise model, told each test set's level."""
    train, val = prep.split.train, prep.split.val
    span = modulus_range(prep.x, prep.layout, train)
    fingerprint = NoiseLikelihoodFingerprint().fit(
        _polar(prep, prep.x[train]), prep.xy_mm[train], span
    )
    detail["validation_mean_error_mm"] = {}

    def predict(raw: np.ndarray, level: str) -> np.ndarray:
        fraction = noise_fraction(level)
        val_rows = _polar(prep, noisy_rows(prep, val, level, seed=1))
        scores = fingerprint.select(val_rows, prep.xy_mm[val], fraction)
        detail["validation_mean_error_mm"][level] = scores
        return fingerprint.predict(_polar(prep, raw), fraction)

    return predict


def _bundle(bundle: Path, detail: dict[str, Any]) -> Predictor:
    """A bundle of ``hynn train`` reused: its fp32 graph on ONNX Runtime."""
    detail["source"] = str(bundle)
    session = ort_session(bundle / FP32_FILE)
    detail["train_seconds"] = BundleManifest.load(bundle).training.get("timings_s", {}).get("train")

    def predict(raw: np.ndarray, level: str) -> np.ndarray:
        return ort_predict(session, raw)

    return predict


def _network(
    prep: Prepared,
    method: str,
    profile: str,
    config: TrainConfig,
    noise_expert: Sequence[str],
    detail: dict[str, Any],
) -> Predictor:
    """The HyNN (with its noise expert when ``noise_expert`` names levels) or a one-branch
    ablation, trained here."""
    branches = {"hynn": "hybrid", "mlp": "mlp", "cnn": "cnn"}[method]
    model, result = train_model(prep, profile, config, branches)  # type: ignore[arg-type]
    detail.update(
        source="trained here",
        profile=profile,
        best_epoch=result.best_epoch,
        epochs_run=result.epochs_run,
        train_seconds=result.seconds,
        learning_curve=[round(h["val_mean_error_mm"], 1) for h in result.history],
    )
    served: Localiser = model
    if noise_expert:
        served, expert = train_noise_expert(prep, model, profile, config, noise_expert)
        detail["train_seconds"] = result.seconds + expert["train_seconds"]
        detail["noise_expert"] = {
            "levels": expert["levels"],
            "threshold": expert["threshold"],
            "learning_curve": [round(h["val_mean_error_mm"], 1) for h in expert["history"]],
        }

    def predict(raw: np.ndarray, level: str) -> np.ndarray:
        return predict_mm(served, raw)

    return predict


def _polar(prep: Prepared, raw: np.ndarray) -> np.ndarray:
    return convert_layout(raw, prep.layout, "polar")


def markdown_table(results: Sequence[MethodResult], store: CsiStore) -> str:
    """Mean error (mm) per antenna count x method, one table per split."""
    methods = [m for m in METHODS if any(r.method == m for r in results)]
    lines = [
        f"Mean Euclidean error on the test split (mm); store `{store.path.name}` "
        f"({store.manifest.get('source', '?')}, {len(store)} positions).",
        "",
    ]
    for split, noise, rows in dict.fromkeys((r.split, r.noise, r.rows) for r in results):
        blocked = ", blocked line of sight" if rows == "blocked" else ""
        lines.append(f"### {split} split, noise {noise}{blocked}")
        lines.append("")
        header = ["antennas", *(METHOD_TITLES[m] for m in methods)]
        if split == "random":
            header.append("paper HyNN (REAL data, random split)")
        lines.append("| " + " | ".join(header) + " |")
        lines.append("|" + "---|" * len(header))
        here = [r for r in results if (r.split, r.noise, r.rows) == (split, noise, rows)]
        for a in sorted({r.n_antennas for r in here}):
            row = [str(a)]
            for m in methods:
                hit = [r for r in here if (r.n_antennas, r.method) == (a, m)]
                row.append(f"{hit[0].metrics['mean_error_mm']:.1f}" if hit else "-")
            if split == "random":
                row.append(f"{TEST_MEAN_ERROR_MM[a]:.2f}" if a in TEST_MEAN_ERROR_MM else "-")
            lines.append("| " + " | ".join(row) + " |")
        lines.append("")
    return "\n".join(lines)


def test_sets(prep: Prepared, noise_levels: Sequence[str]) -> dict[tuple[str, str], np.ndarray]:
    """The test rows at each noise level, clear, and blocked where the store has them."""
    sets = {"clear": prep.split.test, "blocked": prep.split.test_blocked}
    return {
        (level, rows): noisy_rows(prep, index, level)
        for rows, index in sets.items()
        if len(index)
        for level in noise_levels
    }


def evaluate(
    store: CsiStore,
    antennas: Sequence[int],
    out_dir: Path,
    *,
    splits: Sequence[SplitName] = ("random", "spatial"),
    methods: Sequence[str] = ("hynn", "knn", "mlp", "cnn"),
    profile: str = DEFAULT_PROFILE,
    models_dir: Path | None = None,
    config: TrainConfig | None = None,
    layout: FeatureLayout = "polar",
    plots: bool = True,
    noise_levels: Sequence[str] = ("none",),
    noise_expert: Sequence[str] = (),
    clear_training: bool = False,
) -> list[MethodResult]:
    """Every method x split x antenna count x test noise level; writes ``evaluation.md``/``.json``
    and plots (of the noise-free test set). ``clear_training``: a store with people in it is
    trained on (and its bundles reused from) its clear rows alone, and its blocked test rows
    say what a model of the store without people does when someone stands in the way."""
    config = config or TrainConfig()
    out_dir.mkdir(parents=True, exist_ok=True)
    results: list[MethodResult] = []
    jobs = [(s, a) for s in splits for a in antennas]
    for split, n_antennas in tqdm(jobs, desc="evaluate", disable=not config.progress):
        prep = prepare(
            store,
            n_antennas,
            split=split,
            seed=config.seed,
            layout=layout,
            clear_training=clear_training,
        )
        tests = test_sets(prep, noise_levels)
        every = [
            r
            for m in methods
            for r in run_method(
                m,
                prep,
                tests,
                profile=profile,
                config=config,
                models_dir=models_dir,
                noise_expert=noise_expert,
            )
        ]
        results.extend(every)
        here = [r for r in every if (r.noise, r.rows) == (noise_levels[0], "clear")]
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
                "noise": r.noise,
                "rows": r.rows,
                "metrics": r.metrics,
                "seconds": r.seconds,
                "detail": r.detail,
            }
            for r in results
        ],
    }
    (out_dir / "evaluation.json").write_text(json.dumps(payload, indent=2) + "\n")
