"""Speed of the model half: the TINTO layer against TINTOlib, and ONNX Runtime fp32 vs int8.

    .venv/bin/python benchmarks/bench_model.py                     # untrained graphs, compact
    .venv/bin/python benchmarks/bench_model.py --models models/    # the bundles of hynn train

Everything compared is measured in the same run and printed with its ratio; times are the best
of several runs (the machine is shared), so read the ratios rather than the absolute numbers.
Speed does not depend on the
weights, so without --models the graphs are exported from freshly initialised networks.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pandas as pd
import torch

from csi.channel import ChannelModel
from csi.features import to_features
from csi.geometry import antenna_indices, grid_positions_mm
from model_export.data import MinMaxFit
from model_export.export import export_onnx, ort_session, quantise_int8
from model_export.hynn import HyNN, LocaliserNet, MinMax, get_profile
from model_export.tinto import TintoLayer, TintoMap, fit_tintolib


def best_seconds(fn: Callable[[], object], repeat: int, warmup: int = 2) -> float:
    """Fastest of ``repeat`` runs: on a shared CPU the minimum is the stable statistic."""
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return min(times)


def sample_features(n_antennas: int, rows: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    grid = grid_positions_mm(20.0)[:, :2]
    pos = grid[rng.choice(len(grid), rows, replace=False)]
    h = ChannelModel("ULA").csi(pos, rng=rng)[:, list(antenna_indices("ULA", n_antennas))]
    return to_features(h, "polar")


def bench_tinto(n_antennas: int, n_images: int) -> None:
    x = sample_features(n_antennas, 300).astype(np.float64)
    fitted = fit_tintolib(x)
    tmap = TintoMap.from_tintolib(fitted)
    scaled = fitted.transformer.transform(
        pd.DataFrame(x, columns=[f"f{i}" for i in range(x.shape[1])])
    )
    frame = pd.DataFrame(x[:n_images], columns=[f"f{i}" for i in range(x.shape[1])])
    frame["target"] = 0.0
    with tempfile.TemporaryDirectory() as tmp:
        t = time.perf_counter()
        fitted.transform(frame, tmp)
        with_files = (time.perf_counter() - t) / n_images
    # The package's own per-image routine, without its file writing.
    paint = fitted._TINTO__blurringFilterSubmatrix  # noqa: SLF001 - measuring the package itself
    stamp = fitted._TINTO__createFilter()
    coords = fitted.pos_pixel_caract
    routine = best_seconds(
        lambda: paint(np.zeros((35, 35)), stamp, scaled[0], coords), repeat=5, warmup=1
    )
    print(f"\nTINTO, F = {x.shape[1]} ({n_antennas} antennas), occupied pixels:", end=" ")
    rows = []
    for mode in ("scatter", "dense"):
        layer = TintoLayer(tmap, mode)  # type: ignore[arg-type]
        print(f"{layer.n_slots}" if mode == "scatter" else "", end="")
        for batch in (1, 256):
            v = torch.from_numpy(np.asarray(scaled[:batch], dtype=np.float32))
            with torch.no_grad():
                per = best_seconds(lambda layer=layer, v=v: layer(v), repeat=50) / batch
            rows.append((f"layer {mode}, batch {batch}", per))
    print()
    print(f"  TINTOlib transform (npy files)    {with_files * 1e3:9.3f} ms/image")
    print(f"  TINTOlib per-image routine        {routine * 1e3:9.3f} ms/image")
    for name, per in rows:
        print(
            f"  {name:<32}  {per * 1e3:9.4f} ms/image   "
            f"x{routine / per:,.0f} vs routine, x{with_files / per:,.0f} vs transform"
        )


def untrained_graph(n_antennas: int, profile: str, out: Path) -> Path:
    x = sample_features(n_antennas, 300)
    tmap = TintoMap.from_tintolib(fit_tintolib(x))
    scaler = MinMaxFit.fit(x)
    f = x.shape[1]
    net = HyNN(f, tmap, get_profile(profile))
    model = LocaliserNet(MinMax(scaler.scale, scaler.shift), net, MinMax(np.ones(2), np.zeros(2)))
    path = out / f"ula-{n_antennas}"
    path.mkdir(parents=True, exist_ok=True)
    export_onnx(model.eval(), f, path / "model.onnx")
    quantise_int8(path / "model.onnx", path / "model.int8.onnx")
    return path


def bench_onnx(bundle: Path, n_antennas: int, threads: int, batches: list[int]) -> None:
    x = sample_features(n_antennas, max(batches))
    fp32 = ort_session(bundle / "model.onnx", threads)
    int8 = (
        ort_session(bundle / "model.int8.onnx", threads)
        if (bundle / "model.int8.onnx").exists()
        else None
    )
    size = (bundle / "model.onnx").stat().st_size / 1e6
    print(
        f"\nONNX Runtime, {n_antennas} antennas ({bundle}, fp32 {size:.1f} MB), {threads} threads"
    )
    for b in batches:
        feed = {"features": x[:b]}
        t32 = best_seconds(lambda feed=feed: fp32.run(None, feed), repeat=max(60, 2000 // b))
        line = f"  batch {b:4d}: fp32 {t32 * 1e3:8.3f} ms  {b / t32:9,.0f} rows/s"
        if int8 is not None:
            t8 = best_seconds(lambda feed=feed: int8.run(None, feed), repeat=max(60, 2000 // b))
            line += f" | int8 {t8 * 1e3:8.3f} ms  {b / t8:9,.0f} rows/s  speed-up x{t32 / t8:.2f}"
        print(line)


def main() -> None:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--models", type=Path, default=None, help="directory of bundles (ula-N/)")
    p.add_argument("--profile", default="compact", help="profile of untrained graphs")
    p.add_argument("--antennas", type=int, nargs="+", default=[8, 16, 32, 64])
    p.add_argument("--batches", type=int, nargs="+", default=[1, 32, 128])
    p.add_argument("--threads", type=int, default=2, help="ONNX Runtime intra-op threads")
    p.add_argument("--tinto-images", type=int, default=10, help="images TINTOlib writes")
    p.add_argument("--skip-tinto", action="store_true")
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    if not args.skip_tinto:
        for a in (8, 64):
            bench_tinto(a, args.tinto_images)
    with tempfile.TemporaryDirectory() as tmp:
        for a in args.antennas:
            bundle = (
                args.models / f"ula-{a}"
                if args.models
                else untrained_graph(a, args.profile, Path(tmp))
            )
            bench_onnx(bundle, a, args.threads, args.batches)


if __name__ == "__main__":
    main()
