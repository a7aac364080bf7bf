"""The cost/accuracy trade-off of the dataset's three arrays: per array and antenna count, the
HyNN and k-NN on ground the training never saw (the spatial split; ``--split random`` for the
paper's), without noise and at the paper's 'high', beside the network's size and training time;
with ``--blockage-share`` on a store with people in it, the test positions' blocked rows too
(``--clear-training``: the bundles of the store without people, scored on both).

    .venv/bin/python benchmarks/array_tradeoff.py --arrays ULA URA DIS --antennas 8 16 \\
        --data data --work results/arrays \\
        --out benchmarks/results/array_tradeoff/SET/tradeoff.json

It runs the project's own commands: ``hynn data synth --array A --grid-mm 20`` for a store
missing from ``--data`` (``<array>-20mm``, or ``<array>-20mm-people`` with
``--blockage-share``), ``hynn train --split SPLIT`` (every other default) for a bundle missing
from ``--work/models``, then ``hynn evaluate --splits SPLIT --methods hynn knn`` at each noise
level; a bundle already there is reused, and its own manifest
says how it was trained and in how long. The network, and so its cost per frame, depends on the
antenna count alone: ``/locate``'s frames/s are the default bundles' (``default_bundles.py``).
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

from csi.geometry import ARRAY_NAMES
from loadtest.provenance import write_result
from wire import bundle_name

NOISE = ("none", "high")


def _run(args: list[str], steps: list[dict[str, Any]]) -> None:
    shown = shlex.join(["hynn", *args])
    print(f"$ {shown}", flush=True)
    started = time.monotonic()
    subprocess.run([sys.executable, "-m", "hynn", *args], check=True)
    steps.append({"command": shown, "seconds": round(time.monotonic() - started, 1)})


def _store(array: str, share: float, data: Path, steps: list[Any]) -> Path:
    """The array's 20 mm store (with people at ``share``), synthesised when missing."""
    store = data / f"{array.lower()}-20mm{'-people' if share else ''}"
    if not (store / "manifest.json").is_file():
        synth = ["data", "synth", "--array", array, "--grid-mm", "20", "--out", str(store)]
        _run([*synth, *(["--blockage-share", str(share)] if share else [])], steps)
    made = json.loads((store / "manifest.json").read_text()).get("blockage", {}).get("share", 0.0)
    if made != share:
        raise SystemExit(f"{store} has a blockage share of {made}, not {share}")
    return store


def array_rows(
    array: str, antennas: list[int], args: argparse.Namespace, steps: list[Any]
) -> list[dict[str, Any]]:
    """Make what is missing for one array, evaluate it, and collect its rows."""
    share = args.blockage_share
    store = _store(array, share, args.data, steps)
    trained_on = _store(array, 0.0, args.data, steps) if args.clear_training else store
    models = args.work / "models"
    missing = [n for n in antennas if not (models / bundle_name(array, n)).is_dir()]
    if missing:
        train = ["train", "--data", str(trained_on), "--split", args.split, "--out", str(models)]
        _run([*train, "--antennas", *map(str, missing), "--no-progress"], steps)
    out = args.work / f"evaluate-{array.lower()}"
    evaluate = ["evaluate", "--data", str(store), "--models", str(models), "--splits", args.split]
    evaluate += ["--methods", "hynn", "knn", "--noise", *NOISE, "--no-plots", "--out", str(out)]
    evaluate += ["--clear-training"] if args.clear_training else []
    _run([*evaluate, "--antennas", *map(str, antennas), "--no-progress"], steps)
    results = json.loads((out / "evaluation.json").read_text())["results"]
    mean = {
        (r["method"], r["n_antennas"], r["noise"], r.get("rows", "clear")): r["metrics"][
            "mean_error_mm"
        ]
        for r in results
    }
    rows = []
    for n in antennas:
        bundle = models / bundle_name(array, n)
        training = json.loads((bundle / "manifest.json").read_text())["training"]
        row: dict[str, Any] = {"array": array, "antennas": n}
        for noise in NOISE:
            hynn, knn = mean["hynn", n, noise, "clear"], mean["knn", n, noise, "clear"]
            row[noise] = {"hynn_mm": hynn, "knn_mm": knn, "ratio": hynn / knn}
            if ("hynn", n, noise, "blocked") in mean:
                hynn, knn = mean["hynn", n, noise, "blocked"], mean["knn", n, noise, "blocked"]
                blocked = row.setdefault("blocked", {})
                blocked[noise] = {"hynn_mm": hynn, "knn_mm": knn, "ratio": hynn / knn}
        row["parameters"] = training["parameters"]
        row["onnx_bytes"] = (bundle / "model.onnx").stat().st_size
        row["train_seconds"] = training["timings_s"]["train"]
        row["threads"] = training["threads"]
        row["epochs_run"] = training["epochs_run"]
        rows.append(row)
        clean = row["none"]
        print(
            f"{array} {n}: HyNN {clean['hynn_mm']:.1f} mm, k-NN {clean['knn_mm']:.1f} mm "
            f"({clean['ratio']:.2f} x)",
            flush=True,
        )
    return rows


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--arrays", nargs="+", choices=ARRAY_NAMES, default=list(ARRAY_NAMES))
    p.add_argument("--antennas", type=int, nargs="+", choices=(8, 16, 32, 64), default=[8, 16])
    p.add_argument("--data", type=Path, default=Path("data"), help="the stores' folder")
    p.add_argument("--work", type=Path, default=Path("results/arrays"), help="bundles, outputs")
    p.add_argument("--split", choices=("spatial", "random"), default="spatial")
    p.add_argument(
        "--blockage-share",
        type=float,
        default=0.0,
        help="train and test on a store with people in it (hynn data synth --blockage-share)",
    )
    p.add_argument(
        "--clear-training",
        action="store_true",
        help="with --blockage-share: train on the store without people, test on both",
    )
    p.add_argument("--out", type=Path, help="the result file (JSON)")
    args = p.parse_args()
    if args.clear_training and not args.blockage_share:
        p.error("--clear-training needs a --blockage-share")
    steps: list[dict[str, Any]] = []
    rows = [row for array in args.arrays for row in array_rows(array, args.antennas, args, steps)]
    body = {"split": args.split, "blockage_share": args.blockage_share, "noise": list(NOISE)}
    body["clear_training"] = args.clear_training
    write_result(args.out, {**body, "steps": steps, "rows": rows})
    return 0


if __name__ == "__main__":
    sys.exit(main())
