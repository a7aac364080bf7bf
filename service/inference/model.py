"""ONNX Runtime models: each bundle becomes a :class:`Model` (one ``InferenceSession`` with tuned
options) whose runs go to a thread of its own, so inference never blocks the event loop."""

from __future__ import annotations

import logging
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import onnxruntime as ort

from csi.bundle import MANIFEST_FILE, BundleError, BundleManifest
from service.settings import Spinning

log = logging.getLogger("service.inference.model")


@dataclass
class Model:
    """One loaded bundle: its manifest and an ONNX Runtime session of the chosen variant."""

    manifest: BundleManifest
    path: Path
    variant: str
    session: ort.InferenceSession
    executor: ThreadPoolExecutor = field(repr=False)

    @property
    def model_id(self) -> str:
        return self.manifest.model_id

    @property
    def r_m2(self) -> np.ndarray:
        """Measurement covariance for the Kalman filter, m^2."""
        return np.asarray(self.manifest.validation_error_covariance_mm2, dtype=float) / 1e6

    @classmethod
    def load(
        cls,
        bundle_dir: Path,
        variant: str = "fp32",
        threads: int = 2,
        spinning: Spinning = "during-runs",
    ) -> Model:
        manifest = BundleManifest.load(bundle_dir)
        if variant not in manifest.variants:
            log.warning(
                "bundle has no variant, serving fp32",
                extra={"model": manifest.model_id, "variant": variant},
            )
            variant = "fp32"
        options = ort.SessionOptions()
        options.intra_op_num_threads = threads
        options.inter_op_num_threads = 1
        options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        allow = "0" if spinning == "never" else "1"
        options.add_session_config_entry("session.intra_op.allow_spinning", allow)
        if spinning == "during-runs":  # the threads sleep once the last concurrent run returns
            options.add_session_config_entry("session.force_spinning_stop", "1")
        session = ort.InferenceSession(
            str(manifest.variant_path(bundle_dir, variant)),
            sess_options=options,
            providers=["CPUExecutionProvider"],
        )
        executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix=f"ort-{manifest.model_id}")
        return cls(manifest, bundle_dir, variant, session, executor)

    @property
    def outputs(self) -> list[str]:
        """The position, then the per-axis 1-sigma and the x-y error correlation when the
        bundle's graph has them."""
        m = self.manifest
        extra = [name for name in (m.uncertainty_output, m.correlation_output) if name]
        return [m.output_name, *extra]

    def run(self, features: np.ndarray) -> np.ndarray:
        """features float32 [B, F] -> positions mm [B, 2], followed by the position's per-axis
        standard deviation, mm, as columns 2-3 when the bundle has it ([B, 4]) and the
        correlation of its x and y errors as column 4 when it has that too ([B, 5])
        (blocking)."""
        out = self.session.run(self.outputs, {self.manifest.input_name: features})
        return np.concatenate([np.asarray(o, dtype=np.float32) for o in out], axis=1)

    def warm_up(self) -> None:
        """One dummy run so the first real request does not pay for allocation and planning."""
        self.run(np.zeros((1, self.manifest.n_features), dtype=np.float32))

    def describe(self) -> dict[str, Any]:
        m = self.manifest
        return {
            "model_id": m.model_id,
            "array": m.array,
            "n_antennas": m.n_antennas,
            "feature_layout": m.feature_layout,
            "variant": self.variant,
            "variants": sorted(m.variants),
            "validation_error_covariance_mm2": m.validation_error_covariance_mm2,
            "test_metrics": m.test_metrics,
            "training": m.training,
        }


def discover_bundles(models: Path) -> list[Path]:
    """``models`` itself when it is a bundle, else its sub-directories that are bundles."""
    if (models / MANIFEST_FILE).is_file():
        return [models]
    if not models.is_dir():
        raise BundleError(f"models directory {models} does not exist")
    return sorted(p for p in models.iterdir() if (p / MANIFEST_FILE).is_file())
