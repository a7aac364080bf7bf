"""k-NN fingerprinting: the baseline every learned localiser has to beat.

Features are min-max scaled on the training split (the same scaling the networks see); ``k``
and the weighting are chosen on the validation split, never on the test split.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

K_CANDIDATES = (1, 2, 3, 4, 5, 6, 8, 10, 12, 16, 20)


@dataclass
class KnnRegressor:
    """Mean (or inverse-distance weighted mean) position of the k nearest training rows."""

    k_candidates: tuple[int, ...] = K_CANDIDATES
    k: int = 0
    weighted: bool = False

    def fit(self, x_train: np.ndarray, y_train_mm: np.ndarray) -> KnnRegressor:
        from sklearn.neighbors import NearestNeighbors

        self._y = np.asarray(y_train_mm, dtype=np.float64)
        self._nn = NearestNeighbors(algorithm="brute").fit(x_train)
        return self

    def _neighbours(self, x: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        k = min(k, len(self._y))
        dist, idx = self._nn.kneighbors(x, n_neighbors=k)
        return dist, idx

    def _combine(self, dist: np.ndarray, idx: np.ndarray, k: int, weighted: bool) -> np.ndarray:
        d, i = dist[:, :k], idx[:, :k]
        if not weighted:
            return self._y[i].mean(axis=1)
        w = 1.0 / np.maximum(d, 1e-12)
        return (self._y[i] * w[..., None]).sum(axis=1) / w.sum(axis=1, keepdims=True)

    def select(self, x_val: np.ndarray, y_val_mm: np.ndarray) -> dict[str, float]:
        """Pick ``k`` and the weighting with the lowest validation mean error (one search)."""
        dist, idx = self._neighbours(x_val, max(self.k_candidates))
        scores: dict[str, float] = {}
        best = (np.inf, 1, False)
        for k in self.k_candidates:
            if k > dist.shape[1]:
                break
            for weighted in (False, True):
                pred = self._combine(dist, idx, k, weighted)
                err = float(np.linalg.norm(pred - y_val_mm, axis=1).mean())
                scores[f"k={k}{' weighted' if weighted else ''}"] = err
                if err < best[0]:
                    best = (err, k, weighted)
        self.k, self.weighted = best[1], best[2]
        return scores

    def predict(self, x: np.ndarray) -> np.ndarray:
        if not self.k:
            raise RuntimeError("call select() on validation data before predict()")
        dist, idx = self._neighbours(x, self.k)
        return self._combine(dist, idx, self.k, self.weighted)
