"""A tiny trained bundle shared by this package's tests (trained once per session)."""

from __future__ import annotations

from pathlib import Path

import pytest

from csi.store import CsiStore
from model_export.pipeline import train_bundle


@pytest.fixture(scope="session")
def tiny_bundle(tiny_store: CsiStore, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("models")
    return train_bundle(tiny_store, 8, out, profile="tiny", epochs=2, progress=False)
