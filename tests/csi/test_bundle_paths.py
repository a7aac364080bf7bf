"""A bundle's manifest names its variant files: plain names inside the bundle, nothing else."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from csi.bundle import BundleError, BundleManifest
from csi.geometry import antenna_indices
from csi.store import MANIFEST_FILE, sha256_file


def _bundle(root: Path) -> Path:
    """A bundle folder with a well-formed manifest (its "graphs" are a few bytes: only the
    manifest's checks run here)."""
    bundle = root / "ula-8"
    bundle.mkdir()
    for name in ("model.onnx", "model.int8.onnx"):
        (bundle / name).write_bytes(name.encode())
    BundleManifest(
        model_id="ula-8",
        array="ULA",
        antenna_indices=list(antenna_indices("ULA", 8)),
        feature_layout="polar",
        validation_error_covariance_mm2=[[1.0, 0.0], [0.0, 1.0]],
        variants={"fp32": "model.onnx", "int8": "model.int8.onnx"},
    ).write(bundle)
    return bundle


def _name_variant(bundle: Path, name: str, file: Path) -> None:
    """Point the int8 variant at ``name``, with ``file``'s true checksum, so nothing but the
    name itself is wrong."""
    raw = json.loads((bundle / MANIFEST_FILE).read_text())
    raw["variants"]["int8"] = name
    raw["files"][name] = {"sha256": sha256_file(file), "bytes": file.stat().st_size}
    (bundle / MANIFEST_FILE).write_text(json.dumps(raw))


def test_a_well_formed_bundle_loads(tmp_path: Path) -> None:
    m = BundleManifest.load(_bundle(tmp_path))
    assert m.variant_path(tmp_path / "ula-8", "int8") == tmp_path / "ula-8" / "model.int8.onnx"


@pytest.mark.parametrize("name", ["../outside.onnx", "/etc/passwd", "sub/x.onnx", "..", ""])
def test_a_variant_named_by_a_path_is_refused(tmp_path: Path, name: str) -> None:
    bundle = _bundle(tmp_path)
    outside = tmp_path / "outside.onnx"
    outside.write_bytes(b"not this bundle's")
    (bundle / "sub").mkdir()
    (bundle / "sub" / "x.onnx").write_bytes(b"nested")
    target = {"/etc/passwd": Path("/etc/passwd"), "sub/x.onnx": bundle / "sub" / "x.onnx"}
    _name_variant(bundle, name, target.get(name, outside))
    for verify in (True, False):
        with pytest.raises(BundleError, match="must be a plain file name inside the bundle"):
            BundleManifest.load(bundle, verify=verify)


def test_a_variant_linked_out_of_the_bundle_is_refused(tmp_path: Path) -> None:
    bundle = _bundle(tmp_path)
    outside = tmp_path / "outside.onnx"
    outside.write_bytes(b"not this bundle's")
    (bundle / "link.onnx").symlink_to(outside)
    _name_variant(bundle, "link.onnx", outside)  # the checksum matches: only the link is wrong
    for verify in (True, False):
        with pytest.raises(BundleError, match="outside the bundle"):
            BundleManifest.load(bundle, verify=verify)
    manifest = json.loads((bundle / MANIFEST_FILE).read_text())
    with pytest.raises(BundleError, match="outside the bundle"):  # nor can one be written
        BundleManifest(**{**manifest, "files": {}}).write(bundle)


def test_a_link_inside_the_bundle_is_fine(tmp_path: Path) -> None:
    bundle = _bundle(tmp_path)
    (bundle / "same.onnx").symlink_to(bundle / "model.onnx")
    _name_variant(bundle, "same.onnx", bundle / "model.onnx")
    assert BundleManifest.load(bundle).variants["int8"] == "same.onnx"


def test_a_manifest_built_in_memory_cannot_name_a_path_either(tmp_path: Path) -> None:
    bundle = _bundle(tmp_path)
    m = BundleManifest.load(bundle)
    m.variants["int8"] = "../outside.onnx"
    with pytest.raises(BundleError, match="plain file name"):
        m.variant_path(bundle, "int8")
    with pytest.raises(BundleError, match="plain file name"):
        m.write(bundle)
