"""The model bundle: the only contract between training (model_export) and serving (service).

A bundle is a directory such as ``models/ula-64/``::

    model.onnx        fp32 graph: features float32 [B, F] -> position_mm float32 [B, 2]
    model.int8.onnx   optional: the same with MatMul/Gemm dynamically quantised
                      (either graph may also output position_std_mm float32 [B, 2]: per-axis
                      1-sigma in mm, calibrated on validation data; the manifest's
                      ``uncertainty_output`` names it, None when the graph has no such output;
                      and with it position_corr float32 [B, 1]: the correlation of the x and
                      y errors, named by ``correlation_output``)
    manifest.json     everything a consumer needs to feed and trust the graph

Scaling and the TINTO image are inside the graph, so a consumer only has to build the raw
feature vector of :mod:`csi.features` in the manifest's layout. Loading verifies every file's
sha256 and the declared shapes, and fails with :class:`BundleError` naming what is wrong.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from csi.features import FEATURE_LAYOUTS, FeatureLayout, n_features
from csi.geometry import ARRAY_NAMES, N_SUBCARRIERS, ArrayName, antenna_indices
from csi.store import MANIFEST_FILE, sha256_file

BUNDLE_SCHEMA_VERSION = 1
INPUT_NAME = "features"
OUTPUT_NAME = "position_mm"
#: Optional second graph output: per-axis 1-sigma of the position estimate, float32 [B, 2], mm.
UNCERTAINTY_OUTPUT_NAME = "position_std_mm"
#: Optional third graph output: the correlation of the x and y errors, float32 [B, 1], in
#: (-1, 1).
#: A ULA places a source by its angle far better than by its range, so the errors lie along
#: the line to the array, diagonal in x, y away from the array's axis.
CORRELATION_OUTPUT_NAME = "position_corr"
UNITS = "mm"
FRAME = "KU Leuven dataset frame: x along the ULA (index 0 at +2205 mm), y away from the array"


def stated_covariance(std: np.ndarray, corr: float | None = None) -> np.ndarray:
    """The 2 x 2 error covariance a graph's outputs state for one estimate: per-axis stds
    ``std`` and their correlation ``corr`` (None, or NaN: uncorrelated, as a graph without a
    correlation output states it), in the stds' units squared."""
    sx, sy = float(std[0]), float(std[1])
    cxy = 0.0 if corr is None or math.isnan(corr) else float(corr) * sx * sy
    return np.array([[sx * sx, cxy], [cxy, sy * sy]])


class BundleError(Exception):
    """A bundle is missing, corrupted, or does not match what its manifest declares."""


def _check_file_name(variant: str, name: object) -> None:
    """A variant's file is a plain name in the bundle's folder: no path, no way out of it."""
    if (
        not isinstance(name, str)
        or name in ("", ".", "..")
        or any(c in name for c in "/\\\0")
        or Path(name).name != name
    ):
        raise BundleError(
            f"variant {variant!r}: the file {name!r} must be a plain file name inside the "
            "bundle folder (no path, no '..')"
        )


@dataclass
class BundleManifest:
    """What ``manifest.json`` of a bundle holds (schema version 1)."""

    model_id: str
    array: ArrayName
    antenna_indices: list[int]
    feature_layout: FeatureLayout
    #: Validation error covariance of the position estimate, 2 x 2, mm^2 (the Kalman R).
    validation_error_covariance_mm2: list[list[float]]
    #: Variant name -> file name, e.g. {"fp32": "model.onnx", "int8": "model.int8.onnx"}.
    variants: dict[str, str]
    test_metrics: dict[str, Any] = field(default_factory=dict)
    training: dict[str, Any] = field(default_factory=dict)
    #: File name -> {"sha256": ..., "bytes": ...}; filled in by :meth:`write`.
    files: dict[str, dict[str, Any]] = field(default_factory=dict)
    schema_version: int = BUNDLE_SCHEMA_VERSION
    n_subcarriers: int = N_SUBCARRIERS
    input_name: str = INPUT_NAME
    output_name: str = OUTPUT_NAME
    #: Name of the graph's per-frame standard deviation output, or None (older bundles).
    uncertainty_output: str | None = None
    #: Name of the graph's per-frame x-y error correlation output, or None (then the errors
    #: are taken as uncorrelated).
    correlation_output: str | None = None
    units: str = UNITS
    frame: str = FRAME
    #: The bundle's declared version, served as ``model_id@version``; None: the service names
    #: it by its manifest's checksum instead.
    version: str | None = None

    @property
    def n_antennas(self) -> int:
        return len(self.antenna_indices)

    @property
    def n_features(self) -> int:
        return n_features(self.n_antennas)

    def validate(self) -> None:
        """Check the manifest's own consistency (not the files)."""
        if self.schema_version != BUNDLE_SCHEMA_VERSION:
            raise BundleError(
                f"bundle schema version {self.schema_version}; "
                f"this code reads {BUNDLE_SCHEMA_VERSION}"
            )
        if self.array not in ARRAY_NAMES:
            raise BundleError(f"unknown array {self.array!r}")
        if tuple(self.antenna_indices) != antenna_indices(self.array, self.n_antennas):
            raise BundleError(
                f"antenna indices {self.antenna_indices} are not the paper's {self.array} subset"
            )
        if self.feature_layout not in FEATURE_LAYOUTS:
            raise BundleError(f"unknown feature layout {self.feature_layout!r}")
        cov = self.validation_error_covariance_mm2
        if len(cov) != 2 or any(len(row) != 2 for row in cov):
            raise BundleError("validation_error_covariance_mm2 must be 2 x 2")
        if self.uncertainty_output not in (None, UNCERTAINTY_OUTPUT_NAME):
            raise BundleError(
                f"uncertainty_output must be {UNCERTAINTY_OUTPUT_NAME!r} or null, "
                f"got {self.uncertainty_output!r}"
            )
        if self.correlation_output not in (None, CORRELATION_OUTPUT_NAME):
            raise BundleError(
                f"correlation_output must be {CORRELATION_OUTPUT_NAME!r} or null, "
                f"got {self.correlation_output!r}"
            )
        if self.correlation_output is not None and self.uncertainty_output is None:
            raise BundleError("a correlation_output needs an uncertainty_output")
        if not isinstance(self.variants, dict):
            raise BundleError("variants must map a variant name to its file name")
        if "fp32" not in self.variants:
            raise BundleError("a bundle needs an 'fp32' variant")
        for variant, name in self.variants.items():
            _check_file_name(variant, name)

    def variant_path(self, bundle_dir: Path | str, variant: str) -> Path:
        """The file of ``variant``: inside ``bundle_dir`` even after following symlinks, so a
        manifest can never make a consumer read (or checksum) a file outside its bundle."""
        name = self.variants[variant]
        _check_file_name(variant, name)
        path = Path(bundle_dir) / name
        if not path.resolve().is_relative_to(Path(bundle_dir).resolve()):
            raise BundleError(
                f"variant {variant!r}: {path} is a link to {path.resolve()}, outside the bundle"
            )
        return path

    def write(self, bundle_dir: Path | str) -> None:
        """Checksum the variant files and write ``manifest.json`` next to them."""
        bundle_dir = Path(bundle_dir)
        self.validate()
        self.files = {}
        paths = [self.variant_path(bundle_dir, v) for v in self.variants]
        for name, path in sorted({p.name: p for p in paths}.items()):
            if not path.is_file():
                raise BundleError(f"{path} does not exist")
            self.files[name] = {"sha256": sha256_file(path), "bytes": path.stat().st_size}
        (bundle_dir / MANIFEST_FILE).write_text(json.dumps(asdict(self), indent=2) + "\n")

    @classmethod
    def load(cls, bundle_dir: Path | str, verify: bool = True) -> BundleManifest:
        """Read and check a bundle's manifest (and, by default, every file's sha256)."""
        bundle_dir = Path(bundle_dir)
        path = bundle_dir / MANIFEST_FILE
        try:
            raw = json.loads(path.read_text())
        except FileNotFoundError:
            raise BundleError(f"{bundle_dir} is not a model bundle: no {MANIFEST_FILE}") from None
        except json.JSONDecodeError as exc:
            raise BundleError(f"{path} is not valid JSON: {exc}") from None
        try:
            manifest = cls(**raw)
        except TypeError as exc:
            raise BundleError(f"{path}: {exc}") from None
        manifest.validate()
        files = [manifest.variant_path(bundle_dir, v) for v in manifest.variants]
        if verify:
            for file in files:
                name = file.name
                entry = manifest.files.get(name)
                if entry is None:
                    raise BundleError(f"{path} lists no checksum for {name}")
                if not file.is_file():
                    raise BundleError(f"{file} is missing")
                if sha256_file(file) != entry["sha256"]:
                    raise BundleError(f"{file}: sha256 does not match the manifest (corrupted?)")
        return manifest
