"""The paper's recorded TC1 results (../shared) replayed through our filters by
``benchmarks/paper_tc1.py``, run here as a command: ``paper`` mode must reproduce the recorded
filter, and the tuned filter must do at least as well as both the raw predictions and the
paper's filter in at least 12 of the 16 files. Skipped when ../shared is absent (a failure under
CI)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

from csi import paper
from tests.conftest import SHARED, need

ROOT = Path(__file__).resolve().parents[2]
RECORDINGS = SHARED / "data" / "paper-routes" / "TC1"


@pytest.fixture(scope="module")
def rows(tmp_path_factory: pytest.TempPathFactory) -> list[dict[str, Any]]:
    """The benchmark's rows, one per recording."""
    need(RECORDINGS.is_dir(), f"the paper's TC1 recordings ({RECORDINGS})")
    out = tmp_path_factory.mktemp("paper_tc1") / "paper_tc1.json"
    script = ROOT / "benchmarks" / "paper_tc1.py"
    command = [sys.executable, str(script), "--recordings", str(RECORDINGS), "--out", str(out)]
    done = subprocess.run(command, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stdout + done.stderr
    found: list[dict[str, Any]] = json.loads(out.read_text())["rows"]
    assert len(found) == 16, [r["recording"] for r in found]
    return found


def test_paper_mode_reproduces_the_recorded_filter(rows: list[dict[str, Any]]) -> None:
    far = [
        f"{r['recording']}: {r['paper_mode_mean_abs_diff_mm']:.1f} mm from the recorded KalmanX/Y"
        for r in rows
        if r["paper_mode_mean_abs_diff_mm"] > 15.0
    ]
    assert not far, "\n".join(far)
    # and the recorded figures are the paper's Table 3
    for r in rows:
        table = paper.paper_mean_error("TC1", r["noise"], True, r["n_antennas"])
        assert r["paper_filter_mm"] == pytest.approx(table, abs=0.01), r["recording"]


def test_tuned_filter_at_or_below_raw_and_paper_in_12_of_16(rows: list[dict[str, Any]]) -> None:
    lines = [
        f"{r['recording']}: tuned {r['tuned_mm']:.1f}, raw {r['raw_mm']:.1f}, "
        f"paper {r['paper_filter_mm']:.1f}"
        for r in rows
    ]
    assert sum(r["tuned_wins"] for r in rows) >= 12, "\n".join(lines)
