"""ONNX Runtime models: each bundle becomes a :class:`Model` (one ``InferenceSession`` with tuned
options) whose runs go to a thread of its own, so inference never blocks the event loop.

A bundle's version is its manifest's declared ``version`` or else the first 12 hex digits of the
sha256 of its ``manifest.json``, which lists every file's sha256: whatever changes in a bundle
changes its version."""

from __future__ import annotations

import hashlib
import json
import logging
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import onnxruntime as ort

from csi.bundle import MANIFEST_FILE, BundleError, BundleManifest
from csi.features import to_features
from csi.geometry import N_SUBCARRIERS
from service.settings import Spinning

log = logging.getLogger("service.inference.model")

#: What separates a model id from its version where a model is named: ``ula-8@3f2a9c0d1b7e``.
VERSION_SEP = "@"
#: Hex digits of the manifest's sha256 that make a version when the manifest declares none.
VERSION_DIGITS = 12


def bundle_version(bundle_dir: Path) -> str:
    """The bundle's version: its manifest's ``version`` when it declares one, else the start of
    the sha256 of its ``manifest.json``."""
    raw = (bundle_dir / MANIFEST_FILE).read_bytes()
    try:
        declared = json.loads(raw).get("version")
    except (ValueError, AttributeError):
        declared = None  # BundleManifest.load says what is wrong with it
    if declared is None:
        return hashlib.sha256(raw).hexdigest()[:VERSION_DIGITS]
    if (
        not isinstance(declared, str)
        or not 0 < len(declared) <= 64
        or VERSION_SEP in declared
        or any(c.isspace() or not c.isprintable() for c in declared)
    ):
        raise BundleError(
            f"{bundle_dir}: a declared version is 1-64 printable characters without "
            f"spaces or {VERSION_SEP!r}, got {declared!r}"
        )
    return declared


def _session(path: Path, threads: int, spinning: Spinning) -> ort.InferenceSession:
    options = ort.SessionOptions()
    options.intra_op_num_threads = threads
    options.inter_op_num_threads = 1
    options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    allow = "0" if spinning == "never" else "1"
    options.add_session_config_entry("session.intra_op.allow_spinning", allow)
    if spinning == "during-runs":  # the threads sleep once the last concurrent run returns
        options.add_session_config_entry("session.force_spinning_stop", "1")
    return ort.InferenceSession(str(path), sess_options=options, providers=["CPUExecutionProvider"])


@dataclass
class Model:
    """One loaded bundle: its manifest and an ONNX Runtime session of the chosen variant."""

    manifest: BundleManifest
    path: Path
    variant: str
    session: ort.InferenceSession
    executor: ThreadPoolExecutor = field(repr=False)
    version: str

    @property
    def model_id(self) -> str:
        return self.manifest.model_id

    @property
    def name(self) -> str:
        """``model_id@version``: this very bundle, wherever a model is named."""
        return f"{self.model_id}{VERSION_SEP}{self.version}"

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
        version = bundle_version(bundle_dir)
        if variant not in manifest.variants:
            log.warning(
                "bundle has no variant, serving fp32",
                extra={"model": manifest.model_id, "variant": variant},
            )
            variant = "fp32"
        session = _session(manifest.variant_path(bundle_dir, variant), threads, spinning)
        executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix=f"ort-{manifest.model_id}")
        return cls(manifest, bundle_dir, variant, session, executor, version)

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

    def probe(self) -> None:
        """Run a probe frame (every antenna and subcarrier 1 + 0j) through each graph of the
        bundle, served variant or not; :class:`BundleError` unless each gives finite outputs
        of the manifest's shapes (blocking)."""
        m = self.manifest
        frame = to_features(np.ones((1, m.n_antennas, N_SUBCARRIERS), complex), m.feature_layout)
        widths = {m.output_name: 2, m.uncertainty_output: 2, m.correlation_output: 1}
        for variant in sorted(m.variants):
            session = (
                self.session
                if variant == self.variant
                else _session(m.variant_path(self.path, variant), 1, "never")
            )
            try:
                out = session.run(self.outputs, {m.input_name: frame})
            except Exception as exc:  # ONNX Runtime's errors share no base class
                raise BundleError(f"{self.name} {variant}: the probe frame failed: {exc}") from None
            for name, values in zip(self.outputs, out, strict=True):
                got = np.asarray(values)
                if got.shape != (1, widths[name]):
                    raise BundleError(
                        f"{self.name} {variant}: {name} has the shape {list(got.shape)} for "
                        f"one frame, not [1, {widths[name]}]"
                    )
                if not np.isfinite(got).all():
                    raise BundleError(f"{self.name} {variant}: {name} is not finite")

    def describe(self) -> dict[str, Any]:
        m = self.manifest
        return {
            "model_id": m.model_id,
            "version": self.version,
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
    """``models`` itself when it is a bundle, else its sub-directories that are bundles, but
    for hidden ones (``.ula-8.new``: a bundle being copied in)."""
    if (models / MANIFEST_FILE).is_file():
        return [models]
    if not models.is_dir():
        raise BundleError(f"models directory {models} does not exist")
    return sorted(
        p for p in models.iterdir() if not p.name.startswith(".") and (p / MANIFEST_FILE).is_file()
    )
