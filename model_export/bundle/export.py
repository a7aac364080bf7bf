"""ONNX export of a localiser, its int8 variant, and ONNX Runtime inference on a bundle's graphs."""

from __future__ import annotations

import logging
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import torch

from csi.bundle import (
    CORRELATION_OUTPUT_NAME,
    INPUT_NAME,
    OUTPUT_NAME,
    UNCERTAINTY_OUTPUT_NAME,
    BundleError,
    BundleManifest,
)
from model_export.nets.localiser import Localiser

OPSET = 17
FP32_FILE = "model.onnx"
INT8_FILE = "model.int8.onnx"


def export_onnx(model: Localiser, n_features: int, path: Path) -> Path:
    """One self-contained graph, dynamic batch axis: raw features [B, F] -> mm [B, 2].

    A model that also returns standard deviations gets the output ``position_std_mm`` [B, 2],
    and one that returns their correlation too ``position_corr`` [B, 1].
    """
    model = model.cpu().eval()
    dummy = torch.zeros(2, n_features, dtype=torch.float32)
    with torch.no_grad():
        out = model(dummy)
    n_outputs = len(out) if isinstance(out, tuple) else 1
    outputs = [OUTPUT_NAME, UNCERTAINTY_OUTPUT_NAME, CORRELATION_OUTPUT_NAME][:n_outputs]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(
            model,
            (dummy,),
            str(path),
            dynamo=False,  # the TorchScript exporter needs no onnxscript
            opset_version=OPSET,
            input_names=[INPUT_NAME],
            output_names=outputs,
            dynamic_axes={name: {0: "batch"} for name in [INPUT_NAME, *outputs]},
            do_constant_folding=True,
        )
    return path


#: Module paths whose MatMuls multiply by constant transforms, not learned weights.
_EXACT_MODULES = ("/tinto/", "/spread/", "/delay_taps/", "/angle_taps/", "/angle_delay/")


def _exact_matmuls(model_path: Path) -> list[str]:
    """MatMul nodes of constant transforms (the TINTO painting, the noise gate's and the
    network's DFTs): keep them exact, in fp32; int8 is for learned weights, and quantised
    delay taps ruin the int8 graph's accuracy (docs/decisions/003-training-defaults.md).
    The exporter names nodes after the module path.
    """
    import onnx

    graph = onnx.load(str(model_path), load_external_data=False).graph
    return [
        n.name
        for n in graph.node
        if n.op_type == "MatMul" and any(part in n.name for part in _EXACT_MODULES)
    ]


def quantise_int8(fp32_path: Path, int8_path: Path) -> Path:
    """Dynamic int8 quantisation of MatMul/Gemm weights only.

    Convolutions stay fp32: quantised Conv becomes ConvInteger, which the CPU provider lacks.
    Constant transforms (TINTO's stamps, the noise gate's taps) stay fp32 too, so they are exact.
    """
    from onnxruntime.quantization import QuantType, quantize_dynamic

    root = logging.getLogger()
    level = root.level
    root.setLevel(logging.ERROR)  # it advises "pre-processing" on every call, via the root logger
    try:
        quantize_dynamic(
            str(fp32_path),
            str(int8_path),
            op_types_to_quantize=["MatMul", "Gemm"],
            weight_type=QuantType.QInt8,
            nodes_to_exclude=_exact_matmuls(fp32_path),
        )
    finally:
        root.setLevel(level)
    return int8_path


def ort_session(path: Path, threads: int | None = None) -> Any:
    import onnxruntime as ort

    options = ort.SessionOptions()
    if threads:
        options.intra_op_num_threads = threads
        options.inter_op_num_threads = 1
    return ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])


def ort_predict(
    session: Any, features: np.ndarray, batch: int = 512, output: str = OUTPUT_NAME
) -> np.ndarray:
    """One output (default: positions, mm) as float64 [N, 2] from an ONNX session, in chunks."""
    x = np.ascontiguousarray(features, dtype=np.float32)
    outs = [
        session.run([output], {INPUT_NAME: x[i : i + batch]})[0] for i in range(0, len(x), batch)
    ]
    return np.concatenate(outs).astype(np.float64)


def verify_bundle(bundle_dir: Path) -> BundleManifest:
    """Checksums (via the manifest) and graph signatures of every variant of a bundle.

    Raises :class:`BundleError` when a file is corrupted or a graph's input/output does not
    have the names and shapes the manifest declares ([B, F] -> [B, 2], dynamic batch, plus the
    [B, 2] standard deviations when the manifest names an ``uncertainty_output`` and the
    [B, 1] correlation when it names a ``correlation_output``).
    """
    import onnx

    manifest = BundleManifest.load(bundle_dir)
    for variant, name in manifest.variants.items():
        path = Path(bundle_dir) / name
        try:
            graph = onnx.load(str(path), load_external_data=False).graph
        except Exception as exc:  # onnx raises several types on malformed protobufs
            raise BundleError(f"{path}: not a readable ONNX model ({exc})") from None
        expected = {manifest.input_name: manifest.n_features, manifest.output_name: 2}
        if manifest.uncertainty_output is not None:
            expected[manifest.uncertainty_output] = 2
        if manifest.correlation_output is not None:
            expected[manifest.correlation_output] = 1
        for value in [*graph.input, *graph.output]:
            if value.name not in expected:
                raise BundleError(f"{path}: unexpected graph input/output {value.name!r}")
            dims = value.type.tensor_type.shape.dim
            shape = [d.dim_value if d.HasField("dim_value") else d.dim_param for d in dims]
            if len(shape) != 2 or shape[1] != expected[value.name] or isinstance(shape[0], int):
                raise BundleError(
                    f"{path} ({variant}): {value.name} has shape {shape}, "
                    f"the manifest needs [batch, {expected[value.name]}]"
                )
            expected.pop(value.name)
        if expected:
            raise BundleError(f"{path}: graph lacks {', '.join(expected)}")
    return manifest
