"""How the three arrays rank for fingerprinting on the synthetic channel, and why the grid's pitch
decides it.

    .venv/bin/python benchmarks/array_ranking.py --out benchmarks/results/array_ranking/SET/x.json

On the real data, 2-NN fingerprinting with 16 antennas on a random split of the dataset's 5 mm
grid ranks the distributed array first and the ULA last (issue 40). This measures, for each
array's 16-antenna subset (``csi.geometry.antenna_indices``), on the synthetic channel with its
measurement noise:

- how alike two frames ``d`` mm apart are (``|<h1, h2>|`` of the frame-normalised CSI, mean over
  random positions and directions): how far a fingerprint can be interpolated;
- how alike frames of positions more than 200 mm apart are (their 99th percentile): how often
  another place looks the same;
- k-NN (``model_export``'s, its k and weighting chosen on a validation fifth) on a random 80/20
  split of a grid of each ``--pitch-mm`` over four patches, one a square: the mean error (mm).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

import numpy as np

from csi.channel import ChannelModel
from csi.geometry import ARRAY_NAMES, SQUARES_MM, antenna_indices
from loadtest.provenance import write_result
from model_export.evaluate.baselines import KnnRegressor

DISTANCES_MM = (5, 10, 20, 50, 100)
FAR_MM = 200.0


def normalised(
    channel: ChannelModel, columns: list[int], xy_mm: np.ndarray, seed: int
) -> np.ndarray:
    """Noisy frames at ``xy_mm``, the subset's columns, each scaled to unit norm [N, A * 100]."""
    h = channel.csi(xy_mm, rng=np.random.default_rng(seed))[:, columns].reshape(len(xy_mm), -1)
    return h / np.linalg.norm(h, axis=1, keepdims=True)


def similarity(
    channel: ChannelModel, columns: list[int], positions: int, seed: int
) -> dict[str, Any]:
    """Mean similarity at each of :data:`DISTANCES_MM`, and the 99th percentile beyond
    :data:`FAR_MM`."""
    rng = np.random.default_rng(seed)
    squares = [SQUARES_MM[i] for i in rng.integers(0, len(SQUARES_MM), positions)]
    p = np.array([[rng.uniform(x0 + 100, x1 - 100), rng.uniform(y0 + 100, y1 - 100)]
                  for (x0, x1), (y0, y1) in squares])  # fmt: skip
    h = normalised(channel, columns, p, seed)
    near = {}
    for d in DISTANCES_MM:
        angle = rng.uniform(0.0, 2 * np.pi, positions)
        q = p + d * np.stack([np.cos(angle), np.sin(angle)], axis=1)
        near[str(d)] = float(
            np.abs(np.sum(np.conj(h) * normalised(channel, columns, q, seed + d), axis=1)).mean()
        )
    far = np.abs(h @ np.conj(h).T)[np.linalg.norm(p[:, None] - p[None], axis=-1) > FAR_MM]
    return {"near": near, "far_p99": float(np.quantile(far, 0.99))}


def patches_mm(pitch_mm: float, side_mm: float) -> np.ndarray:
    """A grid of ``pitch_mm`` over a ``side_mm`` patch at the centre of each square."""
    steps = np.arange(0.0, side_mm + 1e-9, pitch_mm) - side_mm / 2
    out = []
    for (x0, x1), (y0, y1) in SQUARES_MM:
        xx, yy = np.meshgrid((x0 + x1) / 2 + steps, (y0 + y1) / 2 + steps, indexing="ij")
        out.append(np.stack([xx.ravel(), yy.ravel()], axis=1))
    return np.concatenate(out)


def knn_error(channel: ChannelModel, columns: list[int], pitch_mm: float, side_mm: float,
              seed: int) -> dict[str, float]:  # fmt: skip
    """k-NN's mean error (mm) on a random 80/20 split of the patches' grid."""
    xy = patches_mm(pitch_mm, side_mm)
    h = normalised(channel, columns, xy, seed)
    x = np.concatenate([h.real, h.imag], axis=1).astype(np.float32)
    order = np.random.default_rng(seed).permutation(len(xy))
    test, rest = order[: len(xy) // 5], order[len(xy) // 5 :]
    val, train = rest[: len(rest) // 5], rest[len(rest) // 5 :]
    knn = KnnRegressor().fit(x[train], xy[train])
    knn.select(x[val], xy[val])
    error = np.linalg.norm(knn.predict(x[test]) - xy[test], axis=1)
    return {"positions": float(len(xy)), "k": float(knn.k), "mean_error_mm": float(error.mean())}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--antennas", type=int, default=16, choices=(8, 16, 32))
    p.add_argument("--pitch-mm", type=float, nargs="+", default=[5.0, 20.0, 50.0])
    p.add_argument("--side-mm", type=float, default=500.0, help="each square's patch")
    p.add_argument("--positions", type=int, default=400, help="for the similarity figures")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", type=Path, help="the result file (JSON)")
    args = p.parse_args()
    arrays = {}
    for array in ARRAY_NAMES:
        channel, columns = ChannelModel(array), list(antenna_indices(array, args.antennas))
        figures = similarity(channel, columns, args.positions, args.seed)
        figures["knn"] = {
            f"{pitch:g}": knn_error(channel, columns, pitch, args.side_mm, args.seed)
            for pitch in args.pitch_mm
        }
        arrays[array] = figures
        near = " ".join(f"{d} mm {v:.3f}" for d, v in figures["near"].items())
        knn = " ".join(f"{k} mm grid {v['mean_error_mm']:.1f}" for k, v in figures["knn"].items())
        print(f"{array}: alike at {near}; far p99 {figures['far_p99']:.3f}; k-NN {knn}", flush=True)
    body = {"antennas": args.antennas, "side_mm": args.side_mm, "arrays": arrays}
    write_result(args.out, body)
    return 0


if __name__ == "__main__":
    sys.exit(main())
