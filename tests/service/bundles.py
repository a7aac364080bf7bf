"""A small but genuine bundle for service tests: k-nearest-neighbour fingerprinting as ONNX.

The graph takes raw features like any HyNN bundle (``features`` [B, F] -> ``position_mm``
[B, 2]) and averages the positions of the k closest fingerprints of a synthetic store. It is
written with ``BundleManifest.write``, so the service loads it exactly as it loads HyNN bundles,
with a validation covariance measured on fresh noisy frames.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper

from csi.bundle import BundleManifest
from csi.channel import ChannelModel, ChannelParams
from csi.features import FeatureLayout, to_features
from csi.geometry import SQUARES_MM, antenna_indices
from csi.store import CsiStore


def knn_graph(fingerprints: np.ndarray, positions_mm: np.ndarray, k: int = 4) -> onnx.ModelProto:
    """features [B, F] -> mean position of the k nearest fingerprints (squared L2)."""
    t = fingerprints.astype(np.float32)
    inits = [
        numpy_helper.from_array(np.ascontiguousarray(t.T), "fingerprints_t"),
        numpy_helper.from_array((t.astype(np.float64) ** 2).sum(1).astype(np.float32), "norms"),
        numpy_helper.from_array(np.array(-2.0, dtype=np.float32), "minus_two"),
        numpy_helper.from_array(np.array([k], dtype=np.int64), "k"),
        numpy_helper.from_array(positions_mm.astype(np.float32), "positions"),
    ]
    nodes = [
        helper.make_node("MatMul", ["features", "fingerprints_t"], ["dot"]),
        helper.make_node("Mul", ["dot", "minus_two"], ["dot2"]),
        helper.make_node("Add", ["dot2", "norms"], ["dist"]),
        helper.make_node("Neg", ["dist"], ["score"]),
        helper.make_node("TopK", ["score", "k"], ["_", "nearest"], axis=1),
        helper.make_node("Gather", ["positions", "nearest"], ["near_pos"], axis=0),
        helper.make_node("ReduceMean", ["near_pos"], ["position_mm"], axes=[1], keepdims=0),
    ]
    f = t.shape[1]
    graph = helper.make_graph(
        nodes,
        "knn",
        [helper.make_tensor_value_info("features", TensorProto.FLOAT, ["batch", f])],
        [helper.make_tensor_value_info("position_mm", TensorProto.FLOAT, ["batch", 2])],
        inits,
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    onnx.checker.check_model(model)
    return model


def random_positions_mm(n: int, rng: np.random.Generator) -> np.ndarray:
    """Uniform positions over the four squares."""
    squares = rng.integers(0, len(SQUARES_MM), n)
    lo = np.array([[sq[0][0], sq[1][0]] for sq in SQUARES_MM])[squares]
    hi = np.array([[sq[0][1], sq[1][1]] for sq in SQUARES_MM])[squares]
    return rng.uniform(lo, hi)


def write_knn_bundle(
    store: CsiStore,
    n_antennas: int,
    out_dir: Path,
    layout: FeatureLayout = "cartesian",
    model_id: str | None = None,
    seed: int = 0,
    params: ChannelParams | None = None,
    calibrated: bool = False,
) -> Path:
    """Fit (memorise) the store, measure the validation covariance (on frames of the channel
    ``params``: the store's site), write a bundle. ``calibrated``: the covariance scaled as a
    HyNN bundle's std is, so that the validation rows' 1- and 2-sigma ellipse shares are a
    Gaussian's (the errors are heavy-tailed: the plain covariance overstates the bulk's), those
    shares recorded as its ``test_metrics.uncertainty``."""
    import onnxruntime as ort

    out_dir.mkdir(parents=True, exist_ok=True)
    feats = store.features(slice(None), n_antennas, layout)
    onnx.save(knn_graph(feats, store.xy_mm), out_dir / "model.onnx")
    rng = np.random.default_rng(seed)
    val = random_positions_mm(200, rng)
    cols = store.columns_for(n_antennas)
    frames = ChannelModel(store.array, params or ChannelParams()).csi(val, rng=rng)[:, cols]
    sess = ort.InferenceSession(str(out_dir / "model.onnx"), providers=["CPUExecutionProvider"])
    pred = sess.run(None, {"features": to_features(frames, layout)})[0]
    err = pred - val
    cov = np.cov(err.T)
    metrics: dict[str, object] = {"mean_error_mm": float(np.linalg.norm(err, axis=1).mean())}
    if calibrated:
        from model_export.train.uncertainty import (
            calibration_factor,
            ellipse_coverage,
            mahalanobis,
        )

        std = np.tile(np.sqrt(np.diag(cov)), (len(err), 1))
        corr = np.full(len(err), cov[0, 1] / (std[0, 0] * std[0, 1]))
        c = calibration_factor(mahalanobis(pred, std, val, corr))
        cov *= c * c
        metrics["uncertainty"] = ellipse_coverage(pred, c * std, val, corr)
    manifest = BundleManifest(
        model_id=model_id or f"{store.array.lower()}-{n_antennas}-knn",
        array=store.array,
        antenna_indices=list(antenna_indices(store.array, n_antennas)),
        feature_layout=layout,
        validation_error_covariance_mm2=cov.tolist(),
        variants={"fp32": "model.onnx"},
        test_metrics=metrics,
        training={"kind": "k-nearest-neighbour fingerprints (service test fixture)", "k": 4},
    )
    manifest.write(out_dir)
    return out_dir


def replace_bundle(store: CsiStore, target: Path, staging: Path, seed: int) -> None:
    """A new version of the 8-antenna k-NN bundle in ``target`` (another ``seed``: another
    validation covariance, so another manifest): written aside, then put in its place."""
    write_knn_bundle(store, 8, staging, model_id=target.name, seed=seed)
    put_in_place(staging, target)


def put_in_place(bundle: Path, target: Path) -> None:
    """Copy ``bundle`` over the bundle folder ``target``."""
    shutil.rmtree(target)
    shutil.copytree(bundle, target)
