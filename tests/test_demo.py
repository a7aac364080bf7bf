"""`hynn demo` end to end, as a newcomer runs it, on a tiny grid with tiny models."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

QUICK = [
    "--grid-mm",
    "100",
    "--antennas",
    "8",
    "--profile",
    "tiny",
    "--epochs",
    "2",
    "--quick",
    "--loadtest-duration",
    "0.5",
]


def _demo(cwd: Path, *extra: str) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "MPLBACKEND": "Agg"}
    return subprocess.run(
        [sys.executable, "-m", "hynn", "demo", *QUICK, *extra],
        cwd=cwd,
        env=env,
        capture_output=True,
        text=True,
        timeout=900,
    )


@pytest.mark.slow
def test_demo_runs_every_stage_then_reuses_its_caches(tmp_path):
    first = _demo(tmp_path)
    assert first.returncode == 0, first.stdout[-3000:] + first.stderr[-3000:]
    report = (tmp_path / "results" / "report.md").read_text()
    for section in (
        "## Accuracy of the bundles",
        "## The paper's three experiments",
        "## Load test",
    ):
        assert section in report
    assert "synthetic CSI" in report
    assert "| tuned + odometry |" in report  # the filter with the robot's wheel odometry
    assert (tmp_path / "results" / "loadtest" / "loadtest.json").is_file()
    assert (tmp_path / "results" / "experiments" / "frames.csv").is_file()
    assert "service stopped" not in first.stderr  # the service's log goes to its own file
    second = _demo(tmp_path, "--stages", "prepare")
    assert second.returncode == 0, second.stderr[-3000:]
    assert second.stdout.count("cached:") == 2  # neither the store nor the bundle is redone


def test_demo_reports_a_failed_stage(tmp_path):
    (tmp_path / "data").mkdir()
    result = _demo(tmp_path, "--stages", "evaluate")  # nothing prepared: evaluate must fail
    assert result.returncode == 1
    assert "a stage failed" in result.stderr
