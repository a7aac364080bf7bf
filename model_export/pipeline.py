"""From a CSI store to a verified model bundle: prepare, train, export, measure, write.

:func:`train_bundle` is the one entry point other parts (and their tests) call::

    bundle_dir = train_bundle(store, 8, Path("models"), profile="tiny", epochs=2)

It writes ``models/ula-8/`` with ``model.onnx``, ``model.int8.onnx``, ``manifest.json`` (the
:class:`csi.bundle.BundleManifest` contract) and ``checkpoint.pt`` (for ``hynn export``).
"""

from __future__ import annotations

import subprocess
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from csi.bundle import BundleManifest
from csi.features import FEATURE_LAYOUTS, FeatureLayout, feature_names
from csi.geometry import antenna_indices
from csi.paper import ANTENNA_COUNTS
from csi.store import CsiStore
from model_export.data import MinMaxFit, Split, SplitName, load_features, make_split
from model_export.export import export_onnx, ort_predict, ort_session, quantise_int8
from model_export.hynn import (
    Branches,
    HyNN,
    LocaliserNet,
    MinMax,
    count_parameters,
    get_profile,
)
from model_export.metrics import error_covariance_mm2, localisation_metrics
from model_export.tinto import TintoMap, fit_tinto_map
from model_export.training import TrainConfig, TrainResult, fit

FP32_FILE = "model.onnx"
INT8_FILE = "model.int8.onnx"
CHECKPOINT_FILE = "checkpoint.pt"
#: Training rows TINTOlib sees to place the features (PCA of a [F, rows] table).
TINTO_FIT_ROWS = 500
DEFAULT_EPOCHS = 20


@dataclass
class Prepared:
    """One antenna count of a store, split and scaled (scalers fitted on train rows only)."""

    store: CsiStore
    n_antennas: int
    layout: FeatureLayout
    split: Split
    x: np.ndarray  # scaled features, float32 [N, F]
    y: np.ndarray  # scaled targets, float32 [N, 2]
    xy_mm: np.ndarray  # float64 [N, 2]
    feature_scaler: MinMaxFit
    target_scaler: MinMaxFit
    tinto_map: TintoMap
    seconds: float

    @property
    def n_features(self) -> int:
        return int(self.x.shape[1])

    @property
    def target_span_mm(self) -> np.ndarray:
        return 1.0 / self.target_scaler.scale


def prepare(
    store: CsiStore,
    n_antennas: int,
    *,
    split: SplitName = "random",
    seed: int = 0,
    layout: FeatureLayout = "polar",
    progress: bool = False,
) -> Prepared:
    if n_antennas not in ANTENNA_COUNTS:
        raise ValueError(f"n_antennas must be one of {ANTENNA_COUNTS}, got {n_antennas}")
    if layout not in FEATURE_LAYOUTS:
        raise ValueError(f"unknown feature layout {layout!r}")
    start = time.perf_counter()
    x = load_features(store, n_antennas, layout, progress=progress)
    xy = np.asarray(store.xy_mm, dtype=np.float64)
    parts = make_split(xy, split, seed)
    rng = np.random.default_rng(seed)
    tinto_rows = np.sort(rng.choice(parts.train, min(TINTO_FIT_ROWS, len(parts.train)), False))
    tinto_map = fit_tinto_map(x[tinto_rows])
    feature_scaler = MinMaxFit.fit(x[parts.train])
    # Scale in place, in chunks: the feature matrix can be most of a GB.
    scale32 = feature_scaler.scale.astype(np.float32)
    shift32 = feature_scaler.shift.astype(np.float32)
    for i in range(0, len(x), 4096):
        x[i : i + 4096] -= shift32
        x[i : i + 4096] *= scale32
    target_scaler = MinMaxFit.fit(xy[parts.train])
    y = target_scaler.transform(xy)
    return Prepared(
        store=store,
        n_antennas=n_antennas,
        layout=layout,
        split=parts,
        x=x,
        y=y,
        xy_mm=xy,
        feature_scaler=feature_scaler,
        target_scaler=target_scaler,
        tinto_map=tinto_map,
        seconds=time.perf_counter() - start,
    )


def build_model(prep: Prepared, profile: str, branches: Branches = "hybrid") -> LocaliserNet:
    net = HyNN(prep.n_features, prep.tinto_map, get_profile(profile), branches)
    unscale = prep.target_scaler.inverse()
    return LocaliserNet(
        MinMax(prep.feature_scaler.scale, prep.feature_scaler.shift),
        net,
        MinMax(unscale.scale, unscale.shift),
    )


def train_model(
    prep: Prepared,
    profile: str,
    config: TrainConfig,
    branches: Branches = "hybrid",
) -> tuple[LocaliserNet, TrainResult]:
    """Train the (hybrid or single-branch) network on ``prep``; the result maps raw -> mm."""
    torch.manual_seed(config.seed)  # initial weights depend on the seed only
    model = build_model(prep, profile, branches)
    desc = f"{branches} {prep.n_antennas} ant"
    result = fit(
        model.net,
        prep.x,
        prep.y,
        prep.split.train,
        prep.split.val,
        prep.target_span_mm,
        config,
        desc=desc,
    )
    return model.cpu().eval(), result


def predict_mm(model: LocaliserNet, scaled_x: np.ndarray, batch: int = 1024) -> np.ndarray:
    """PyTorch eval predictions (mm) from already-scaled features."""
    model.eval()
    out = []
    with torch.no_grad():
        for i in range(0, len(scaled_x), batch):
            xb = torch.from_numpy(np.ascontiguousarray(scaled_x[i : i + batch]))
            out.append(model.target_unscaler(model.net(xb)).numpy())
    return np.concatenate(out).astype(np.float64)


def raw_features(prep: Prepared, rows: np.ndarray) -> np.ndarray:
    """Unscaled features of some rows, as a consumer of the bundle would feed them."""
    return prep.store.features(rows, prep.n_antennas, prep.layout)


def git_commit() -> dict[str, Any]:
    root = Path(__file__).resolve().parents[1]
    try:
        commit = subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=root, capture_output=True, text=True, timeout=10
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--", "model_export", "csi"],
            cwd=root,
            capture_output=True,
            text=True,
            timeout=10,
        ).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return {"commit": "unknown", "dirty": None}
    return {"commit": commit or "unknown", "dirty": bool(dirty)}


def save_checkpoint(model: LocaliserNet, prep: Prepared, profile: str, path: Path) -> None:
    """Everything ``hynn export`` needs to rebuild the graph without the store."""
    torch.save(
        {
            "state_dict": model.state_dict(),
            "profile": profile,
            "branches": model.net.branches,
            "n_features": prep.n_features,
            "tinto_map": prep.tinto_map.to_dict(),
            "layout": prep.layout,
            "n_antennas": prep.n_antennas,
            "array": prep.store.array,
        },
        path,
    )


def load_checkpoint(path: Path) -> tuple[LocaliserNet, dict[str, Any]]:
    from model_export.tinto import blur_stamp

    ckpt = torch.load(path, map_location="cpu", weights_only=False)
    tmap = ckpt["tinto_map"]
    tinto_map = TintoMap(
        rows=np.asarray(tmap["rows"], dtype=np.int64),
        cols=np.asarray(tmap["cols"], dtype=np.int64),
        stamp=blur_stamp(),
        pixels=int(tmap["pixels"]),
    )
    n = int(ckpt["n_features"])
    net = HyNN(n, tinto_map, get_profile(ckpt["profile"]), ckpt["branches"])
    model = LocaliserNet(MinMax(np.ones(n), np.zeros(n)), net, MinMax(np.ones(2), np.zeros(2)))
    model.load_state_dict(ckpt["state_dict"])
    return model.eval(), ckpt


def bundle_name(array: str, n_antennas: int) -> str:
    return f"{array.lower()}-{n_antennas}"


def train_bundle(
    store: CsiStore,
    n_antennas: int,
    out_dir: Path,
    *,
    profile: str = "compact",
    epochs: int = DEFAULT_EPOCHS,
    split: SplitName = "random",
    seed: int = 0,
    layout: FeatureLayout = "polar",
    device: str = "auto",
    progress: bool = True,
    int8: bool = True,
    batch_size: int = 128,
    learning_rate: float = 1e-3,
    threads: int = 1,
) -> Path:
    """Train a HyNN on ``store`` and write the bundle ``out_dir/<array>-<n_antennas>/``.

    Returns the bundle directory. Test metrics are those of the exported fp32 graph (what the
    service runs); the manifest's covariance comes from validation residuals.
    """
    t0 = time.perf_counter()
    prep = prepare(store, n_antennas, split=split, seed=seed, layout=layout, progress=progress)
    config = TrainConfig(
        epochs=epochs,
        batch_size=batch_size,
        learning_rate=learning_rate,
        seed=seed,
        device=device,
        progress=progress,
        threads=threads,
    )
    model, result = train_model(prep, profile, config)
    bundle = Path(out_dir) / bundle_name(store.array, n_antennas)
    bundle.mkdir(parents=True, exist_ok=True)
    t_export = time.perf_counter()
    export_onnx(model, prep.n_features, bundle / FP32_FILE)
    variants = {"fp32": FP32_FILE}
    if int8:
        quantise_int8(bundle / FP32_FILE, bundle / INT8_FILE)
        variants["int8"] = INT8_FILE
    export_s = time.perf_counter() - t_export
    save_checkpoint(model, prep, profile, bundle / CHECKPOINT_FILE)

    val_pred = predict_mm(model, prep.x[prep.split.val])
    covariance = error_covariance_mm2(val_pred, prep.xy_mm[prep.split.val])
    test_rows = prep.split.test
    test_raw = raw_features(prep, test_rows)
    truth = prep.xy_mm[test_rows]
    test_metrics: dict[str, Any] = {
        "fp32": localisation_metrics(ort_predict(ort_session(bundle / FP32_FILE), test_raw), truth)
    }
    if int8:
        int8_pred = ort_predict(ort_session(bundle / INT8_FILE), test_raw)
        test_metrics["int8"] = localisation_metrics(int8_pred, truth)
    test_metrics["validation"] = localisation_metrics(val_pred, prep.xy_mm[prep.split.val])

    manifest = BundleManifest(
        model_id=bundle.name,
        array=store.array,
        antenna_indices=list(antenna_indices(store.array, n_antennas)),
        feature_layout=layout,
        validation_error_covariance_mm2=covariance,
        variants=variants,
        test_metrics=test_metrics,
        training={
            "method": "hynn",
            "profile": get_profile(profile).to_dict(),
            "parameters": count_parameters(model),
            "seed": seed,
            "split": {"name": split, **prep.split.sizes()},
            "epochs_max": epochs,
            "epochs_run": result.epochs_run,
            "best_epoch": result.best_epoch,
            "batch_size": batch_size,
            "learning_rate": learning_rate,
            "device": result.device,
            "threads": threads,
            "history": result.history,
            "tinto": {"fit_rows": TINTO_FIT_ROWS, "pixels": prep.tinto_map.pixels},
            "feature_order": f"{feature_names(n_antennas, layout)[0]}, "
            f"{feature_names(n_antennas, layout)[1]}, ... (csi.features order)",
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
    return bundle


#: Largest ONNX-vs-PyTorch difference (mm) a re-export accepts.
PARITY_TOLERANCE_MM = 0.1


def reexport_bundle(bundle: Path, out: Path | None = None, *, int8: bool = True) -> Path:
    """Rebuild a bundle's graphs from its checkpoint, check parity, rewrite the manifest."""
    import shutil
    from dataclasses import replace

    from csi.bundle import BundleError

    bundle = Path(bundle)
    manifest = BundleManifest.load(bundle, verify=False)
    ckpt_path = bundle / CHECKPOINT_FILE
    if not ckpt_path.is_file():
        raise BundleError(f"{bundle} has no {CHECKPOINT_FILE} to export from")
    model, _ = load_checkpoint(ckpt_path)
    target = Path(out) if out is not None else bundle
    target.mkdir(parents=True, exist_ok=True)
    if target.resolve() != bundle.resolve():
        shutil.copy2(ckpt_path, target / CHECKPOINT_FILE)
    export_onnx(model, manifest.n_features, target / FP32_FILE)
    variants = {"fp32": FP32_FILE}
    if int8:
        quantise_int8(target / FP32_FILE, target / INT8_FILE)
        variants["int8"] = INT8_FILE
    elif (target / INT8_FILE).exists() and target.resolve() == bundle.resolve():
        (target / INT8_FILE).unlink()
    # Parity on inputs spread over the training range of every feature.
    scaler = model.feature_scaler
    u = torch.rand(64, manifest.n_features, generator=torch.Generator().manual_seed(0))
    raw = (u / scaler.scale + scaler.shift).numpy()
    with torch.no_grad():
        expected = model(torch.from_numpy(raw)).numpy()
    got = ort_predict(ort_session(target / FP32_FILE), raw)
    worst = float(np.abs(got - expected).max())
    if worst > PARITY_TOLERANCE_MM:
        raise BundleError(f"ONNX differs from PyTorch by {worst:.3f} mm (> 0.1 mm)")
    training = dict(manifest.training)
    training["reexport"] = {"from": str(bundle), "parity_max_diff_mm": worst, "code": git_commit()}
    replace(manifest, variants=variants, training=training, files={}).write(target)
    return target
