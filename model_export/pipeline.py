"""From a CSI store to a verified model bundle: train, export, measure, write; and re-export.

:func:`train_bundle` is the one entry point other parts (and their tests) call::

    bundle_dir = train_bundle(store, 8, Path("models"), profile="grid-tiny", epochs=2)

It writes ``models/ula-8/`` with ``model.onnx``, ``model.int8.onnx``, ``manifest.json`` (the
:class:`csi.bundle.BundleManifest` contract) and ``checkpoint.pt`` (for ``hynn export``).
By default the graph holds two networks, one for clean frames and a noise expert, and a gate
(train/noise_expert.py); :func:`add_noise_expert` gives an existing bundle its expert.
Preparation, model building, training and checkpoints live in their own modules.
"""

from __future__ import annotations

import shutil
import time
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import torch

from csi.bundle import (
    CORRELATION_OUTPUT_NAME,
    UNCERTAINTY_OUTPUT_NAME,
    BundleError,
    BundleManifest,
)
from csi.features import FeatureLayout, feature_names
from csi.geometry import antenna_indices
from csi.noise import NOISE_LEVELS
from csi.store import CsiStore
from model_export.bundle.checkpoint import (
    CHECKPOINT_FILE,
    TRAINING_STATE_FILE,
    load_checkpoint,
    save_checkpoint,
)
from model_export.bundle.export import (
    FP32_FILE,
    INT8_FILE,
    export_onnx,
    ort_predict,
    ort_session,
    quantise_int8,
)
from model_export.bundle.provenance import git_commit
from model_export.defaults import DEFAULT_NOISE_EXPERT, DEFAULT_PROFILE
from model_export.evaluate.metrics import error_covariance_mm2, localisation_metrics
from model_export.nets.localiser import Localiser, NoiseGatedLocaliser, count_parameters
from model_export.nets.profiles import get_profile
from model_export.train.augment import noisy_rows
from model_export.train.config import TrainConfig
from model_export.train.data import SplitName
from model_export.train.noise_expert import train_noise_expert
from model_export.train.prepare import Prepared, prepare
from model_export.train.training import predict_mm, train_model
from model_export.train.uncertainty import ellipse_coverage, fit_std_head
from wire import bundle_name

#: The noise expert's resumable training state (beside the clean network's).
EXPERT_STATE_FILE = "training-state.expert.pt"
#: Raw test rows kept in the checkpoint for the re-export parity check.
PROBE_ROWS = 64
#: Largest ONNX-vs-PyTorch difference (mm) a re-export accepts.
PARITY_TOLERANCE_MM = 0.1


def _write_graphs(model: Localiser, n_features: int, bundle: Path, int8: bool) -> dict[str, str]:
    export_onnx(model, n_features, bundle / FP32_FILE)
    variants = {"fp32": FP32_FILE}
    if int8:
        quantise_int8(bundle / FP32_FILE, bundle / INT8_FILE)
        variants["int8"] = INT8_FILE
    return variants


@torch.no_grad()
def _expert_share(model: NoiseGatedLocaliser, raw: np.ndarray) -> float:
    """Share of rows the gate sends to the noise expert."""
    return float(model.noisy(torch.from_numpy(np.ascontiguousarray(raw))).float().mean())


def _test_metrics(
    bundle: Path, prep: Prepared, variants: dict[str, str], model: Localiser
) -> dict[str, Any]:
    """What the served graphs do on the test split: each variant, each noise level, the std;
    and the same on the test positions' blocked rows, in a store that has them."""
    test = prep.split.test
    sessions = {v: ort_session(bundle / f) for v, f in variants.items()}
    out: dict[str, Any] = {
        variant: localisation_metrics(ort_predict(session, prep.x[test]), prep.xy_mm[test])
        for variant, session in sessions.items()
    }
    out |= _fp32_metrics(sessions["fp32"], prep, test, model)
    blocked = prep.split.test_blocked
    if len(blocked):
        truth = prep.xy_mm[blocked]
        out["blocked"] = {
            **localisation_metrics(ort_predict(sessions["fp32"], prep.x[blocked]), truth),
            **_fp32_metrics(sessions["fp32"], prep, blocked, model),
        }
    return out


def _fp32_metrics(fp32: Any, prep: Prepared, rows: np.ndarray, model: Localiser) -> dict[str, Any]:
    """The fp32 graph's std on ``rows``, and its errors and std at each noise level."""
    truth = prep.xy_mm[rows]
    out: dict[str, Any] = {"uncertainty": _coverage(fp32, prep.x[rows], truth), "noise": {}}
    for level in NOISE_LEVELS:
        noisy = noisy_rows(prep, rows, level)
        metrics: dict[str, Any] = dict(localisation_metrics(ort_predict(fp32, noisy), truth))
        metrics["uncertainty"] = _coverage(fp32, noisy, truth)
        if isinstance(model, NoiseGatedLocaliser):
            metrics["expert_share"] = _expert_share(model, noisy)
        out["noise"][level] = metrics
    return out


def _coverage(session: Any, raw: np.ndarray, truth: np.ndarray) -> dict[str, float]:
    """The graph's ellipse shares on ``raw`` rows (with its correlation output if it has one)."""
    names = {o.name for o in session.get_outputs()}
    corr = None
    if CORRELATION_OUTPUT_NAME in names:
        corr = ort_predict(session, raw, output=CORRELATION_OUTPUT_NAME)[:, 0]
    std = ort_predict(session, raw, output=UNCERTAINTY_OUTPUT_NAME)
    return ellipse_coverage(ort_predict(session, raw), std, truth, corr)


def _correlated(model: Localiser) -> bool:
    """Whether the model's graph outputs the x-y error correlation."""
    clean = model.clean if isinstance(model, NoiseGatedLocaliser) else model
    return clean.std_head is not None and clean.std_head.correlated


def _write_bundle(
    model: Localiser,
    prep: Prepared,
    bundle: Path,
    training: dict[str, Any],
    *,
    profile: str,
    int8: bool,
    started: float,
    earlier_s: float = 0.0,
) -> Path:
    """Graphs, checkpoint, test metrics and the manifest of a trained ``model``.

    ``started`` (``time.perf_counter()``) and ``earlier_s`` make the manifest's total time.
    """
    t_export = time.perf_counter()
    variants = _write_graphs(model, prep.n_features, bundle, int8)
    training["timings_s"]["export"] = time.perf_counter() - t_export
    store = prep.store
    save_checkpoint(
        model,
        bundle / CHECKPOINT_FILE,
        profile=profile,
        n_antennas=prep.n_antennas,
        layout=prep.layout,
        array=store.array,
        probe=prep.x[prep.split.test[:PROBE_ROWS]],
    )
    val = prep.split.val
    val_pred = predict_mm(model, prep.x[val])
    test_metrics = _test_metrics(bundle, prep, variants, model)
    test_metrics["validation"] = localisation_metrics(val_pred, prep.xy_mm[val])
    training["timings_s"]["total"] = earlier_s + time.perf_counter() - started
    BundleManifest(
        model_id=bundle.name,
        array=store.array,
        antenna_indices=list(antenna_indices(store.array, prep.n_antennas)),
        feature_layout=prep.layout,
        validation_error_covariance_mm2=error_covariance_mm2(val_pred, prep.xy_mm[val]),
        variants=variants,
        uncertainty_output=UNCERTAINTY_OUTPUT_NAME,
        correlation_output=CORRELATION_OUTPUT_NAME if _correlated(model) else None,
        test_metrics=test_metrics,
        training=training,
    ).write(bundle)
    return bundle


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
    noise_expert: Sequence[str] = DEFAULT_NOISE_EXPERT,
    **overrides: Any,
) -> Path:
    """Train a network on ``store`` and write the bundle ``out_dir/<array>-<n_antennas>/``.

    ``config`` (default: ``hynn train``'s defaults) with ``overrides`` replaced, e.g.
    ``epochs=2, progress=False``. ``noise_expert``: the noise levels of the second network
    (() = none). Training resumes from the bundle directory's training states when they are
    of the same configuration. Test metrics are those of the exported fp32 graph (what the
    service runs); the covariance and the std calibration come from validation rows.
    """
    given = replace(config or TrainConfig(), **overrides)
    config = given.for_antennas(n_antennas)
    t0 = time.perf_counter()
    prep = prepare(
        store, n_antennas, split=split, seed=config.seed, layout=layout, progress=config.progress
    )
    bundle = Path(out_dir) / bundle_name(store.array, n_antennas)
    bundle.mkdir(parents=True, exist_ok=True)
    state_paths = [bundle / TRAINING_STATE_FILE, bundle / EXPERT_STATE_FILE]
    model, result = train_model(prep, profile, config, state_path=state_paths[0])
    rows = prep.split.std_rows
    uncertainty = fit_std_head(model, prep.x[rows], prep.y[rows], prep.target_span_mm, config.seed)
    names = feature_names(n_antennas, layout)
    training: dict[str, Any] = {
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
        "loss": config.loss,
        "augment": list(config.augment),
        "device": result.device,
        "threads": config.threads or torch.get_num_threads(),
        "history": result.history,
        "uncertainty": uncertainty,
        "feature_order": f"{names[0]}, {names[1]}, ... (csi.features order)",
        "store": {"path": str(store.path), "manifest": store.manifest},
        "code": git_commit(),
        "timings_s": {"prepare": prep.seconds, "train": result.seconds},
    }
    served: Localiser = model
    if noise_expert:
        served, training["noise_expert"] = train_noise_expert(
            prep, model, profile, given, noise_expert, state_paths[1]
        )
        training["parameters"] = count_parameters(served)
        training["timings_s"]["train"] += training["noise_expert"]["train_seconds"]
    _write_bundle(served, prep, bundle, training, profile=profile, int8=int8, started=t0)
    for path in state_paths:
        path.unlink(missing_ok=True)
    return bundle


def add_noise_expert(
    bundle: Path,
    store: CsiStore,
    levels: Sequence[str] = DEFAULT_NOISE_EXPERT,
    *,
    config: TrainConfig | None = None,
    int8: bool = True,
    **overrides: Any,
) -> Path:
    """Give a one-network bundle its noise expert, trained on the store it was trained on.

    The split, seed and layout are the bundle's; ``config`` (default: ``hynn train``'s) sets
    the expert's training. The bundle is rewritten in place; its clean network is unchanged.
    """
    bundle = Path(bundle)
    manifest = BundleManifest.load(bundle)
    trained = manifest.training
    model, ckpt = load_checkpoint(bundle / CHECKPOINT_FILE)
    if isinstance(model, NoiseGatedLocaliser):
        raise BundleError(f"{bundle} already has a noise expert")
    if trained.get("store", {}).get("manifest") != store.manifest:
        raise ValueError(f"{bundle} was not trained on the store {store.path}")
    overrides["seed"] = int(trained["seed"])  # the split and the weights follow the bundle's
    config = replace(config or TrainConfig(), **overrides)
    t0 = time.perf_counter()
    prep = prepare(
        store,
        int(ckpt["n_antennas"]),
        split=trained["split"]["name"],
        seed=config.seed,
        layout=manifest.feature_layout,
        progress=config.progress,
    )
    state_path = bundle / EXPERT_STATE_FILE
    gated, info = train_noise_expert(prep, model, ckpt["profile"], config, levels, state_path)
    training = dict(trained)
    training.update(
        noise_expert={**info, "added_by": "add_noise_expert", "code": git_commit()},
        parameters=count_parameters(gated),
    )
    timings = dict(trained.get("timings_s", {}))
    timings["train"] = timings.get("train", 0.0) + info["train_seconds"]
    training["timings_s"] = timings
    _write_bundle(
        gated,
        prep,
        bundle,
        training,
        profile=ckpt["profile"],
        int8=int8,
        started=t0,
        earlier_s=float(timings.get("total", 0.0)),
    )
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
