"""The default bundles' headline figures, measured by one command: the README's results table.

    .venv/bin/python benchmarks/default_bundles.py --data data/ula-20mm --models models \\
        --work results/default-bundles \\
        --out benchmarks/results/default_bundles/SET/default-bundles.json

It runs the project's own commands in ``--work`` (what is there is reused, as ``hynn demo``
reuses its store and bundles) and collects their figures with the provenance block of
:mod:`loadtest.provenance`; ``benchmarks/tables.py`` renders the file into the README's table and
``docs/results.md``:

1. ``hynn demo`` (its store and bundles, the evaluation on the random split, the experiment grid
   with and without wheel odometry, the load test): the random split's errors, without noise and
   at the paper's noise levels, and the int8 graph's come from each bundle's ``test_metrics``;
   the TC1 route's error from the grid's ``frames.csv``; frames/s from ``loadtest.json``;
2. ``hynn train --split spatial`` and ``hynn evaluate --splits spatial``: ground never surveyed;
3. ``hynn evaluate --profile grid --methods knn``: k-NN on the raw subcarriers.
"""

from __future__ import annotations

import argparse
import json
import shlex
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

from csi.bundle import BundleError, BundleManifest
from csi.noise import NOISE_LEVELS
from csi.options import add_antennas
from csi.paper import TEST_MEAN_ERROR_MM
from loadtest.provenance import write_result
from simulator_client.records import WITH_ODOMETRY, read_frames_csv
from simulator_client.scores import summarise
from wire import bundle_name

ANTENNAS = (8, 16, 32, 64)
#: The route and filter of the table's tracking row.
TRACKING_CASE, TRACKING_KALMAN = "TC1", "tuned" + WITH_ODOMETRY


def _hynn(*args: str) -> list[str]:
    return [sys.executable, "-m", "hynn", *args]


def _run(command: list[str], steps: list[dict[str, Any]]) -> None:
    """Run one of the project's commands, and keep it and its wall time for the provenance."""
    shown = shlex.join(["hynn", *command[3:]])
    print(f"$ {shown}", flush=True)
    started = time.monotonic()
    subprocess.run(command, check=True)
    steps.append({"command": shown, "seconds": round(time.monotonic() - started, 1)})


def _bundles_ready(models: Path, antennas: tuple[int, ...]) -> bool:
    try:
        for n in antennas:
            BundleManifest.load(models / bundle_name("ULA", n))
    except BundleError:
        return False
    return True


def _evaluation(path: Path, method: str, split: str) -> dict[int, float]:
    """Test mean error (mm) per antenna count of ``method`` without noise in an evaluation.json."""
    rows = json.loads((path / "evaluation.json").read_text())["results"]
    return {
        r["n_antennas"]: r["metrics"]["mean_error_mm"]
        for r in rows
        if r["method"] == method and r["split"] == split and r["noise"] == "none"
    }


def _random_split(models: Path, antennas: tuple[int, ...]) -> dict[str, dict[int, float]]:
    """Each bundle's own test figures on the random split, as ``hynn train`` recorded them."""
    rows: dict[str, dict[int, float]] = {"none": {}, "int8": {}, "sigma1": {}, "sigma2": {}}
    rows.update({level: {} for level in NOISE_LEVELS})
    for n in antennas:
        metrics = BundleManifest.load(models / bundle_name("ULA", n)).test_metrics
        rows["none"][n] = metrics["fp32"]["mean_error_mm"]
        if "int8" in metrics:
            rows["int8"][n] = metrics["int8"]["mean_error_mm"]
        for level in NOISE_LEVELS:
            rows[level][n] = metrics["noise"][level]["mean_error_mm"]
        cover = metrics["uncertainty"]
        rows["sigma1"][n] = 100.0 * cover["within_1_sigma"]
        rows["sigma2"][n] = 100.0 * cover["within_2_sigma"]
    return rows


def _grid(frames_csv: Path) -> list[dict[str, Any]]:
    """Each run of the experiment grid: its key and its mean and p90 error (mm)."""
    runs = []
    for record in read_frames_csv(frames_csv):
        summary = summarise(record)
        key = {f: getattr(record.key, f) for f in ("case", "noise", "n_antennas", "kalman")}
        runs.append(
            {**key, "mean_mm": round(summary.mean_mm, 1), "p90_mm": round(summary.p90_mm, 1)}
        )
    return runs


def _tracking(grid: list[dict[str, Any]]) -> dict[int, float]:
    """The tracking row: the mean error of the TC1 runs without noise, tuned with odometry."""
    return {
        r["n_antennas"]: r["mean_mm"]
        for r in grid
        if (r["case"], r["noise"], r["kalman"]) == (TRACKING_CASE, "none", TRACKING_KALMAN)
    }


#: The load test's server configurations that are fp32 with micro-batching: ``hynn demo``'s own
#: server (``as-running``: ``hynn serve`` with its defaults) and the spawned one of that name.
FP32_BATCHED = ("as-running", "fp32-batched")


def _throughput(loadtest_json: Path) -> dict[int, float]:
    """The best fp32 micro-batched frames/s with binary bodies, per antenna count."""
    best: dict[int, float] = {}
    for p in json.loads(loadtest_json.read_text())["points"]:
        if p["config"] in FP32_BATCHED and p["encoding"] == "binary":
            n, rate = p["n_antennas"], p["summary"]["frames_per_s"]
            best[n] = max(best.get(n, 0.0), rate)
    return best


def measure(data: Path, models: Path, work: Path, antennas: tuple[int, ...]) -> dict[str, Any]:
    """Run (or reuse) every stage in ``work`` and collect the table's rows."""
    steps: list[dict[str, Any]] = []
    counts = [str(n) for n in antennas]
    demo, spatial_models = work / "demo", work / "models-spatial"
    _run(
        _hynn("demo", "--data", str(data), "--models", str(models), "--antennas", *counts)
        + ["--out", str(demo)],
        steps,
    )
    if not _bundles_ready(spatial_models, antennas):
        _run(
            _hynn("train", "--data", str(data), "--split", "spatial", "--antennas", *counts)
            + ["--out", str(spatial_models)],
            steps,
        )
    evaluate = _hynn("evaluate", "--data", str(data), "--antennas", *counts, "--no-plots")
    _run(
        evaluate
        + ["--models", str(spatial_models), "--splits", "spatial", "--methods", "hynn", "knn"]
        + ["--out", str(work / "spatial")],
        steps,
    )
    _run(
        evaluate
        + ["--profile", "grid", "--splits", "random", "spatial", "--methods", "knn"]
        + ["--out", str(work / "knn-raw")],
        steps,
    )
    random = _random_split(models, antennas)
    grid = _grid(demo / "experiments" / "frames.csv")
    rows = {
        "random_none": random["none"],
        "random_high": random["high"],
        **{f"random_{level}": random[level] for level in NOISE_LEVELS},
        "spatial_none": _evaluation(work / "spatial", "hynn", "spatial"),
        "int8_random_none": random["int8"],
        "knn_inputs_random_none": _evaluation(demo / "evaluation", "knn", "random"),
        "knn_raw_random_none": _evaluation(work / "knn-raw", "knn", "random"),
        "knn_inputs_spatial_none": _evaluation(work / "spatial", "knn", "spatial"),
        "knn_raw_spatial_none": _evaluation(work / "knn-raw", "knn", "spatial"),
        "within_1_sigma_pct": random["sigma1"],
        "within_2_sigma_pct": random["sigma2"],
        "tracking_tc1_odometry": _tracking(grid),
        "frames_per_s": _throughput(demo / "loadtest" / "loadtest.json"),
        "paper_real_data": {n: TEST_MEAN_ERROR_MM[n] for n in antennas},
    }
    training = {
        n: BundleManifest.load(models / bundle_name("ULA", n)).training.get("timings_s", {})
        for n in antennas
    }
    return {
        "antennas": list(antennas),
        "steps": steps,
        "rows": rows,
        "training_timings_s": training,
        "grid": grid,
    }


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--data", type=Path, default=Path("data/ula-20mm"), help="the default store")
    p.add_argument("--models", type=Path, default=Path("models"), help="the default bundles")
    p.add_argument("--work", type=Path, default=Path("results/default-bundles"), help="stages")
    p.add_argument("--out", type=Path, required=True, help="the result file (JSON)")
    add_antennas(p)
    args = p.parse_args()
    try:
        body = measure(args.data, args.models, args.work, tuple(args.antennas))
    except subprocess.CalledProcessError as exc:
        print(f"default_bundles: a stage failed (exit {exc.returncode})", file=sys.stderr)
        return 1
    write_result(args.out, body)
    return 0


if __name__ == "__main__":
    sys.exit(main())
