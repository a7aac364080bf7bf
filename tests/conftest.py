"""Fixtures shared by every part's tests: small synthetic stores made on the fly."""

from __future__ import annotations

from pathlib import Path

import pytest

from csi.channel import synthesise_store
from csi.store import CsiStore

SHARED = Path(__file__).resolve().parents[1].parent / "shared"
REAL_DATA = SHARED / "data" / "kuleuven-ultra-dense"


@pytest.fixture(scope="session")
def tiny_store(tmp_path_factory: pytest.TempPathFactory) -> CsiStore:
    """ULA store on a 50 mm grid of the four squares (2,704 positions, a few seconds)."""
    out = tmp_path_factory.mktemp("stores") / "ula-50mm"
    return synthesise_store(out, pitch_mm=50.0, seed=0)


@pytest.fixture
def real_data() -> Path:
    """The real KU Leuven sample files in ../shared, or a clean skip when they are absent."""
    if not REAL_DATA.is_dir():
        pytest.skip(f"real KU Leuven samples not found at {REAL_DATA}")
    return REAL_DATA
