"""From a CSI store to a verified model bundle: train, export, measure, write; and re-export.

:func:`train_bundle` is the one entry point other parts (and their tests) call::

    bundle_dir = train_bundle(store, 8, Path("models"), profile="grid-tiny", epochs=2)

It writes ``models/ula-8/`` with ``model.onnx``, ``model.int8.onnx``, ``manifest.json`` (the
:class:`csi.bundle.BundleManifest` contract) and ``checkpoint.pt`` (for ``hynn export``).
Preparation, model building, training and checkpoints live in their own modules.
"""

from __future__ import annotations

import shutil
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import torch

from csi.bundle import UNCERTAINTY_OUTPUT_NAME, BundleError, BundleManifest
from csi.features import FeatureLayout, feature_names
from csi.geometry import antenna_indices
from csi.noise import NOISE_LEVELS, PolarNoise
from csi.store import CsiStore
from model_export.augment import NoiseAugmenter, add_noise, modulus_range
from model_export.build import build_model, get_profile
from model_export.checkpoint import (
    CHECKPOINT_FILE,
    TRAINING_STATE_FILE,
    load_checkpoint,
    save_checkpoint,
)
from model_export.data import SplitName
from model_export.defaults import DEFAULT_PROFILE
from model_export.export import export_onnx, ort_predict, ort_session, quantise_int8
from model_export.hynn import Branches, LocaliserNet, count_parameters
from model_export.metrics import error_covariance_mm2, localisation_metrics
from model_export.prepare import Prepared, prepare
from model_export.provenance import git_commit
from model_export.training import TrainConfig, TrainResult, fit
from model_export.uncertainty import ellipse_coverage, fit_std_head

FP32_FILE = "model.onnx"
INT8_FILE = "model.int8.onnx"
#: Raw test rows kept in the checkpoint for the re-export parity check.
PROBE_ROWS = 64
#: Largest ONNX-vs-PyTorch difference (mm) a re-export accepts.
PARITY_TOLERANCE_MM = 0.1


def train_model(
    prep: Prepared,
    profile: str,
    config: TrainConfig,
    branches: Branches = "hybrid",
    state_path: Path | None = None,
) -> tuple[LocaliserNet, TrainResult]:
    """Train a network of ``profile`` on ``prep``; the result maps raw features -> mm."""
    torch.manual_seed(config.seed)  # initial weights depend on the seed only
    model = build_model(prep, profile, branches, config.seed)
    augment = None
    if config.augment:
        span = modulus_range(prep.x, prep.layout, prep.split.train)
        augment = NoiseAugmenter(prep.layout, span, config.augment)
    tag = {"profile": profile, "branches": branches, "split": prep.split.name}
    result = fit(
        model,
        prep.x,
        prep.y,
        prep.split.train,
        prep.split.val,
        prep.target_span_mm,
        config,
        desc=f"{profile} {branches} {prep.n_antennas} ant",
        augment=augment,
        state_path=state_path,
        tag=tag,
    )
    return model.cpu().eval(), result


@torch.no_grad()
def predict_mm(model: LocaliserNet, raw_x: np.ndarray, batch: int = 1024) -> np.ndarray:
    """PyTorch eval predictions (mm) of raw feature rows."""
    model.eval()
    out = []
    for i in range(0, len(raw_x), batch):
        xb = torch.from_numpy(np.ascontiguousarray(raw_x[i : i + batch]))
        out.append(model.target_unscaler(model.scaled(xb)).numpy())
    return np.concatenate(out).astype(np.float64)


def noisy_rows(prep: Prepared, rows: np.ndarray, level: str, seed: int = 0) -> np.ndarray:
    """Raw features of ``rows`` with the paper's noise at ``level`` (seeded, repeatable)."""
    noise = PolarNoise(modulus_range(prep.x, prep.layout, prep.split.train), level)
    return add_noise(prep.x[rows], prep.layout, noise, np.random.default_rng(seed))


def bundle_name(array: str, n_antennas: int) -> str:
    return f"{array.lower()}-{n_antennas}"


def _write_graphs(model: LocaliserNet, n_features: int, bundle: Path, int8: bool) -> dict[str, str]:
    export_onnx(model, n_features, bundle / FP32_FILE)
    variants = {"fp32": FP32_FILE}
    if int8:
        quantise_int8(bundle / FP32_FILE, bundle / INT8_FILE)
        variants["int8"] = INT8_FILE
    return variants


def _test_metrics(bundle: Path, prep: Prepared, variants: dict[str, str]) -> dict[str, Any]:
    """What the served graphs do on the test split: each variant, each noise level, the std."""
    test = prep.split.test
    truth = prep.xy_mm[test]
    raw = prep.x[test]
    out: dict[str, Any] = {}
    sessions = {v: ort_session(bundle / f) for v, f in variants.items()}
    for variant, session in sessions.items():
        out[variant] = localisation_metrics(ort_predict(session, raw), truth)
    fp32 = sessions["fp32"]
    out["uncertainty"] = ellipse_coverage(
        ort_predict(fp32, raw), ort_predict(fp32, raw, output=UNCERTAINTY_OUTPUT_NAME), truth
    )
    out["noise"] = {
        level: localisation_metrics(ort_predict(fp32, noisy_rows(prep, test, level)), truth)
        for level in NOISE_LEVELS
    }
    return out


def train_bundle(
    store: CsiStore,
    n_antennas: int,
    out_dir: Path,
    *,
    profile: str = DEFAULT_PROFILE,
    split: SplitName = "random",
    layout: FeatureLayout = "polar",
    config: TrainConfig | None = None,
    int8: bool = True,
    **overrides: Any,
) -> Path:
    """Train a network on ``store`` and write the bundle ``out_dir/<array>-<n_antennas>/``.

    ``config`` (default: ``hynn train``'s defaults) with ``overrides`` replaced, e.g.
    ``epochs=2, progress=False``. Training resumes from the bundle directory's training
    state when one of the same configuration is there. Test metrics are those of the exported
    fp32 graph (what the service runs); the covariance and the std calibration come from
    validation rows.
    """
    config = replace(config or TrainConfig(), **overrides)
    t0 = time.perf_counter()
    prep = prepare(
        store, n_antennas, split=split, seed=config.seed, layout=layout, progress=config.progress
    )
    bundle = Path(out_dir) / bundle_name(store.array, n_antennas)
    bundle.mkdir(parents=True, exist_ok=True)
    state_path = bundle / TRAINING_STATE_FILE
    model, result = train_model(prep, profile, config, state_path=state_path)
    val = prep.split.val
    uncertainty = fit_std_head(model, prep.x[val], prep.y[val], prep.target_span_mm, config.seed)
    t_export = time.perf_counter()
    variants = _write_graphs(model, prep.n_features, bundle, int8)
    export_s = time.perf_counter() - t_export
    save_checkpoint(
        model,
        bundle / CHECKPOINT_FILE,
        profile=profile,
        n_antennas=n_antennas,
        layout=layout,
        array=store.array,
        probe=prep.x[prep.split.test[:PROBE_ROWS]],
    )
    val_pred = predict_mm(model, prep.x[val])
    test_metrics = _test_metrics(bundle, prep, variants)
    test_metrics["validation"] = localisation_metrics(val_pred, prep.xy_mm[val])
    names = feature_names(n_antennas, layout)
    manifest = BundleManifest(
        model_id=bundle.name,
        array=store.array,
        antenna_indices=list(antenna_indices(store.array, n_antennas)),
        feature_layout=layout,
        validation_error_covariance_mm2=error_covariance_mm2(val_pred, prep.xy_mm[val]),
        variants=variants,
        uncertainty_output=UNCERTAINTY_OUTPUT_NAME,
        test_metrics=test_metrics,
        training={
            "method": "hynn",
            "profile": get_profile(profile).to_dict(),
            "parameters": count_parameters(model),
            "seed": config.seed,
            "split": {"name": split, **prep.split.sizes()},
            "epochs_max": config.epochs,
            "epochs_run": result.epochs_run,
            "best_epoch": result.best_epoch,
            "resumed_from_epoch": result.resumed_from_epoch,
            "batch_size": config.batch_size,
            "learning_rate": config.learning_rate,
            "weight_decay": config.weight_decay,
            "schedule": config.schedule,
            "augment": list(config.augment),
            "device": result.device,
            "threads": config.threads or torch.get_num_threads(),
            "history": result.history,
            "uncertainty": uncertainty,
            "feature_order": f"{names[0]}, {names[1]}, ... (csi.features order)",
            "store": {"path": str(store.path), "manifest": store.manifest},
            "code": git_commit(),
            "timings_s": {
                "prepare": prep.seconds,
                "train": result.seconds,
                "export": export_s,
                "total": time.perf_counter() - t0,
            },
        },
    )
    manifest.write(bundle)
    state_path.unlink(missing_ok=True)
    return bundle


def reexport_bundle(bundle: Path, out: Path | None = None, *, int8: bool = True) -> Path:
    """Rebuild a bundle's graphs from its checkpoint, check parity, rewrite the manifest."""
    bundle = Path(bundle)
    manifest = BundleManifest.load(bundle, verify=False)
    ckpt_path = bundle / CHECKPOINT_FILE
    if not ckpt_path.is_file():
        raise BundleError(f"{bundle} has no {CHECKPOINT_FILE} to export from")
    model, ckpt = load_checkpoint(ckpt_path)
    if "probe" not in ckpt:
        raise BundleError(f"{ckpt_path} predates re-export probes; retrain the bundle")
    target = Path(out) if out is not None else bundle
    target.mkdir(parents=True, exist_ok=True)
    if target.resolve() != bundle.resolve():
        shutil.copy2(ckpt_path, target / CHECKPOINT_FILE)
    variants = _write_graphs(model, manifest.n_features, target, int8)
    if not int8 and (target / INT8_FILE).exists() and target.resolve() == bundle.resolve():
        (target / INT8_FILE).unlink()
    raw = np.asarray(ckpt["probe"], dtype=np.float32)
    expected = predict_mm(model, raw)
    got = ort_predict(ort_session(target / FP32_FILE), raw)
    worst = float(np.abs(got - expected).max())
    if worst > PARITY_TOLERANCE_MM:
        raise BundleError(f"ONNX differs from PyTorch by {worst:.3f} mm (> 0.1 mm)")
    training = dict(manifest.training)
    training["reexport"] = {"from": str(bundle), "parity_max_diff_mm": worst, "code": git_commit()}
    replace(manifest, variants=variants, training=training, files={}).write(target)
    return target
