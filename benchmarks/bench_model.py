"""Speed of the model half: training steps, the TINTO layer, and ONNX Runtime fp32 vs int8.

    .venv/bin/python benchmarks/bench_model.py                     # untrained graphs, grid
    .venv/bin/python benchmarks/bench_model.py --models models/    # the bundles of hynn train
    .venv/bin/python benchmarks/bench_model.py --train-step --skip-tinto --skip-onnx
    .venv/bin/python benchmarks/bench_model.py --train-jobs --train-profiles angle-taps \
        --skip-tinto --skip-onnx
    .venv/bin/python benchmarks/bench_model.py --out FILE.json     # and the figures as JSON

``--train-jobs`` compares the cached step's rate in one process on every core with that of one
process per core, one thread each, side by side (``hynn train --jobs``).

``--train-step`` times one training step (forward, backward, AdamW) per row for each profile
and antenna count at 1 thread and at every core, from raw rows and from the rows' cached
weight-free transforms (as training without augmentation runs), and prints where the time goes
(the top operators of torch's profiler); then the cached step with PyTorch's default AdamW
against the fused one training uses, and the noise experts' augmentation of a batch with fresh
draws against an epoch's pool (``model_export.train.augment.DrawPool``).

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
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import torch

from csi.channel import ChannelModel
from csi.features import to_features
from csi.geometry import antenna_indices, grid_positions_mm
from loadtest.provenance import write_result
from model_export.bundle.export import export_onnx, ort_session, quantise_int8
from model_export.nets.gridnet import GridProfile
from model_export.nets.localiser import LocaliserNet
from model_export.nets.profiles import get_profile, new_model
from model_export.nets.tinto import TintoLayer, TintoMap, fit_tintolib
from model_export.train.augment import NoiseAugmenter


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


def bench_tinto(n_antennas: int, n_images: int) -> dict[str, Any]:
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
    return {
        "antennas": n_antennas,
        "features": x.shape[1],
        "transform_ms": with_files * 1e3,
        "routine_ms": routine * 1e3,
        "layer_ms": {name: per * 1e3 for name, per in rows},
    }


def untrained_model(n_antennas: int, profile: str) -> LocaliserNet:
    """Fresh weights (speed does not depend on them); a TINTO map fitted for HyNN profiles."""
    tmap = None
    if not isinstance(get_profile(profile), GridProfile):
        tmap = TintoMap.from_tintolib(fit_tintolib(sample_features(n_antennas, 300)))
    return new_model(profile, n_antennas, "polar", "hybrid", tmap)


def untrained_graph(n_antennas: int, profile: str, out: Path) -> Path:
    model = untrained_model(n_antennas, profile)
    f = 2 * n_antennas * 100
    path = out / f"ula-{n_antennas}"
    path.mkdir(parents=True, exist_ok=True)
    export_onnx(model.eval(), f, path / "model.onnx")
    quantise_int8(path / "model.onnx", path / "model.int8.onnx")
    return path


def bench_onnx(
    bundle: Path, n_antennas: int, threads: int, batches: list[int]
) -> list[dict[str, Any]]:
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
    rows = []
    for b in batches:
        feed = {"features": x[:b]}
        t32 = best_seconds(lambda feed=feed: fp32.run(None, feed), repeat=max(60, 2000 // b))
        line = f"  batch {b:4d}: fp32 {t32 * 1e3:8.3f} ms  {b / t32:9,.0f} rows/s"
        t8 = None
        if int8 is not None:
            t8 = best_seconds(lambda feed=feed: int8.run(None, feed), repeat=max(60, 2000 // b))
            line += f" | int8 {t8 * 1e3:8.3f} ms  {b / t8:9,.0f} rows/s  speed-up x{t32 / t8:.2f}"
        print(line)
        rows.append(
            {
                "antennas": n_antennas,
                "threads": threads,
                "fp32_mb": size,
                "batch": b,
                "fp32_ms": t32 * 1e3,
                "int8_ms": None if t8 is None else t8 * 1e3,
            }
        )
    return rows


def training_step(
    optimiser: torch.optim.Optimizer,
    forward: Callable[[torch.Tensor], torch.Tensor],
    inputs: torch.Tensor,
    y: torch.Tensor,
) -> Callable[[], None]:
    def step() -> None:
        optimiser.zero_grad()
        torch.nn.functional.mse_loss(forward(inputs), y).backward()
        optimiser.step()

    return step


def bench_train_step(
    profiles: list[str], antennas: list[int], batch: int = 128
) -> list[dict[str, Any]]:
    """ms per row of a training step, 1 thread vs every core, from raw rows (what training
    with noise augmentation does) and from their cached weight-free transforms (training
    without), and the profile of one run from raw rows."""
    from torch.profiler import ProfilerActivity, profile

    cores = torch.get_num_threads()
    print(
        f"\nTraining step (batch {batch}, AdamW, MSE), ms per row; 1 vs {cores} threads; "
        "from raw rows | from cached transforms"
    )
    rows = []
    for name in profiles:
        for a in antennas:
            model = untrained_model(a, name).train()
            x = torch.from_numpy(sample_features(a, batch))
            with torch.no_grad():
                fixed = model.fixed(x)
            y = torch.rand(batch, 2)
            optimiser = torch.optim.AdamW(model.parameters())

            step = training_step(optimiser, model.scaled, x, y)
            cached_step = training_step(optimiser, model.scaled_fixed, fixed, y)

            per, cached = {}, {}
            for threads in (1, cores):
                torch.set_num_threads(threads)
                per[threads] = best_seconds(step, repeat=5) / batch
                cached[threads] = best_seconds(cached_step, repeat=5) / batch
            torch.set_num_threads(1)
            with profile(activities=[ProfilerActivity.CPU]) as prof:
                for _ in range(3):
                    step()
            events = sorted(prof.key_averages(), key=lambda e: -e.self_cpu_time_total)
            total = sum(e.self_cpu_time_total for e in events)
            top = ", ".join(
                f"{e.key.removeprefix('aten::')} {100 * e.self_cpu_time_total / total:.0f} %"
                for e in events[:5]
            )
            torch.set_num_threads(cores)
            fused = torch.optim.AdamW(model.parameters(), fused=True)
            fused_step = training_step(fused, model.scaled_fixed, fixed, y)
            fused_s = best_seconds(fused_step, repeat=5) / batch
            print(
                f"  {name:<12} {a:2d} ant: {per[1] * 1e3:7.3f} (1 thread)  "
                f"{per[cores] * 1e3:7.3f} ({cores}) | {cached[1] * 1e3:7.3f} (1)  "
                f"{cached[cores] * 1e3:7.3f} ({cores})   1 thread, raw rows: {top}\n"
                f"  {'':<12} {a:2d} ant: cached, {cores} threads, AdamW default / fused "
                f"{cached[cores] * 1e3:7.3f} / {fused_s * 1e3:7.3f}  x{cached[cores] / fused_s:.2f}"
            )
            rows.append(
                {
                    "profile": name,
                    "antennas": a,
                    "batch": batch,
                    "threads": cores,
                    "raw_ms": {str(k): v * 1e3 for k, v in per.items()},
                    "cached_ms": {str(k): v * 1e3 for k, v in cached.items()},
                    "fused_ms": fused_s * 1e3,
                    "top_ops": top,
                }
            )
    return rows


def cached_step_seconds(n_antennas: int, profile: str, threads: int, steps: int = 60) -> float:
    """Mean seconds of a cached training step (fused AdamW) on ``threads`` threads; also what
    each process of :func:`bench_train_jobs` runs."""
    torch.set_num_threads(threads)
    model = untrained_model(n_antennas, profile).train()
    with torch.no_grad():
        fixed = model.fixed(torch.from_numpy(sample_features(n_antennas, 128)))
    optimiser = torch.optim.AdamW(model.parameters(), fused=True)
    step = training_step(optimiser, model.scaled_fixed, fixed, torch.rand(128, 2))
    for _ in range(5):
        step()
    t = time.perf_counter()
    for _ in range(steps):
        step()
    return (time.perf_counter() - t) / steps


def bench_train_jobs(profile: str, antennas: list[int]) -> list[dict[str, Any]]:
    """Training steps per second of one process on every core against one process per core
    with one thread each, side by side (what ``hynn train --jobs`` runs)."""
    from concurrent.futures import ProcessPoolExecutor
    from multiprocessing import get_context

    from model_export.parallel import usable_cores

    cores = usable_cores()
    print(f"\nCached training steps of {profile} (batch 128, fused AdamW), steps per second")
    rows = []
    for a in antennas:
        together = cached_step_seconds(a, profile, cores)
        alone = cached_step_seconds(a, profile, 1)
        with ProcessPoolExecutor(cores, mp_context=get_context("spawn")) as pool:
            side = list(pool.map(cached_step_seconds, [a] * cores, [profile] * cores, [1] * cores))
        rate = sum(1 / s for s in side)
        print(
            f"  {a:2d} ant: one process, {cores} threads {1 / together:6.1f} "
            f"({together * 1e3:.1f} ms a step) | one process, 1 thread {1 / alone:6.1f} "
            f"({alone * 1e3:.1f} ms) | {cores} processes of 1 thread side by side "
            f"{rate:6.1f} ({', '.join(f'{s * 1e3:.1f}' for s in side)} ms)  "
            f"x{rate * together:.2f}"
        )
        rows.append(
            {
                "profile": profile,
                "antennas": a,
                "cores": cores,
                "together_ms": together * 1e3,
                "alone_ms": alone * 1e3,
                "side_by_side_ms": [s * 1e3 for s in side],
            }
        )
    return rows


def bench_augment(antennas: list[int], batch: int = 128) -> list[dict[str, Any]]:
    """ms per batch of the noise experts' augmentation (the paper's low, medium and high noise
    drawn per row): fresh draws, and an epoch's pool read at a random offset."""
    print(f"\nNoise augmentation of a batch of {batch} (low / medium / high per row), ms")
    rows = []
    for a in antennas:
        x = sample_features(a, batch)
        moduli = x[:, 0::2]
        augment = NoiseAugmenter("polar", (float(moduli.min()), float(moduli.max())),
                                 ("low", "medium", "high"))  # fmt: skip
        rng = np.random.default_rng(0)
        epoch = augment.for_epoch(rng, x.shape)
        fresh = best_seconds(partial(augment, x, rng), repeat=20)
        pooled = best_seconds(partial(epoch, x, rng), repeat=20)
        print(
            f"  {a:2d} ant: fresh draws {fresh * 1e3:6.2f}  epoch pool {pooled * 1e3:6.2f}  "
            f"x{fresh / pooled:.2f}"
        )
        rows.append(
            {"antennas": a, "batch": batch, "fresh_ms": fresh * 1e3, "pool_ms": pooled * 1e3}
        )
    return rows


def main() -> None:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--models", type=Path, default=None, help="directory of bundles (ula-N/)")
    p.add_argument("--profile", default="grid", help="profile of untrained graphs")
    p.add_argument("--train-step", action="store_true", help="time and profile training steps")
    p.add_argument(
        "--train-jobs",
        action="store_true",
        help="training steps of one process on every core against one process per core",
    )
    p.add_argument(
        "--train-profiles", nargs="+", default=["grid", "angle-delay", "compact"], help="profiles"
    )
    p.add_argument("--skip-onnx", action="store_true")
    p.add_argument("--antennas", type=int, nargs="+", default=[8, 16, 32, 64])
    p.add_argument("--batches", type=int, nargs="+", default=[1, 32, 128])
    p.add_argument("--threads", type=int, default=2, help="ONNX Runtime intra-op threads")
    p.add_argument("--tinto-images", type=int, default=10, help="images TINTOlib writes")
    p.add_argument("--skip-tinto", action="store_true")
    p.add_argument("--out", type=Path, help="also write the figures, with provenance, as JSON")
    args = p.parse_args()
    sections: dict[str, Any] = {}
    if args.train_step:
        sections["train_step"] = bench_train_step(args.train_profiles, args.antennas)
        sections["augment"] = bench_augment(args.antennas)
    if args.train_jobs:
        sections["train_jobs"] = [
            row for name in args.train_profiles for row in bench_train_jobs(name, args.antennas)
        ]
    torch.set_num_threads(args.threads)
    if not args.skip_tinto:
        sections["tinto"] = [bench_tinto(a, args.tinto_images) for a in (8, 64)]
    if not args.skip_onnx:
        sections["onnx"] = []
        with tempfile.TemporaryDirectory() as tmp:
            for a in args.antennas:
                bundle = (
                    args.models / f"ula-{a}"
                    if args.models
                    else untrained_graph(a, args.profile, Path(tmp))
                )
                sections["onnx"] += bench_onnx(bundle, a, args.threads, args.batches)
    if "onnx" in sections:
        sections["graphs"] = str(args.models) if args.models else f"untrained {args.profile}"
    write_result(args.out, sections)


if __name__ == "__main__":
    main()
