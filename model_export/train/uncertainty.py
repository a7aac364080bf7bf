"""Per-frame uncertainty: the std head fitted and calibrated on held-out (validation) rows.

With the network frozen, a linear layer on the head's last hidden layer predicts per-axis
standard deviations and the correlation of the x and y errors by Gaussian likelihood of the
validation residuals; one scale factor then makes the 1- and 2-sigma ellipses hold their share
of validation points (39.3 % and 86.5 % for a 2-D Gaussian). The test split checks the result
(:func:`ellipse_coverage`). The correlation matters: a ULA places a source by its angle far
better than by its range, so away from the array's axis the errors are diagonal in x, y, and
axis-aligned ellipses hold too many points at 1 sigma and too few at 2
(docs/decisions/009-fix-uncertainty.md).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import torch

from model_export.nets.localiser import LocaliserNet, StdHead

#: Share of a 2-D Gaussian inside its k-sigma ellipse: 1 - exp(-k^2 / 2).
EXPECTED_COVERAGE = {1: 1.0 - math.exp(-0.5), 2: 1.0 - math.exp(-2.0)}
STEPS = 300


def mahalanobis(
    pred_mm: np.ndarray,
    std_mm: np.ndarray,
    true_mm: np.ndarray,
    corr: np.ndarray | None = None,
) -> np.ndarray:
    """Per-row Mahalanobis distance of the error under the Gaussian of stds ``std_mm`` and
    x-y correlation ``corr`` (None: uncorrelated, ``sqrt((dx/sx)^2 + (dy/sy)^2)``)."""
    z = (np.asarray(pred_mm) - np.asarray(true_mm)) / np.asarray(std_mm)
    if corr is None:
        return np.sqrt((z**2).sum(axis=1))
    return np.sqrt(_squared_distance(z, np.asarray(corr, dtype=np.float64)))


def _squared_distance(z: Any, rho: Any) -> Any:
    """Squared Mahalanobis distance of per-axis standardised errors ``z`` [B, 2] with
    correlation ``rho`` [B] (numpy arrays or torch tensors alike)."""
    return (z[:, 0] ** 2 - 2.0 * rho * z[:, 0] * z[:, 1] + z[:, 1] ** 2) / (1.0 - rho * rho)


def ellipse_coverage(
    pred_mm: np.ndarray,
    std_mm: np.ndarray,
    true_mm: np.ndarray,
    corr: np.ndarray | None = None,
) -> dict[str, float]:
    """Share of points inside the 1- and 2-sigma ellipses, beside the Gaussian's shares."""
    m = mahalanobis(pred_mm, std_mm, true_mm, corr)
    out: dict[str, float] = {}
    for k, expected in EXPECTED_COVERAGE.items():
        out[f"within_{k}_sigma"] = float((m <= k).mean())
        out[f"expected_{k}_sigma"] = expected
    out["median_std_x_mm"] = float(np.median(std_mm[:, 0]))
    out["median_std_y_mm"] = float(np.median(std_mm[:, 1]))
    if corr is not None:
        out["median_abs_corr"] = float(np.median(np.abs(corr)))
    return out


def calibration_factor(m: np.ndarray) -> float:
    """The scale ``c`` of the std that best matches both ellipse shares on these rows."""
    grid = np.exp(np.linspace(np.log(0.05), np.log(20.0), 2000))
    worst = [
        max(abs(float((m <= k * c).mean()) - e) for k, e in EXPECTED_COVERAGE.items()) for c in grid
    ]
    return float(grid[int(np.argmin(worst))])


def fit_std_head(
    model: LocaliserNet,
    x_val: np.ndarray,
    y_val_scaled: np.ndarray,
    span_mm: np.ndarray,
    seed: int = 0,
) -> dict[str, float]:
    """Fit ``model.std_head`` on validation rows (raw features, scaled targets); in place.

    Returns the calibration factor and the validation ellipse shares after calibration.
    """
    if model.std_head is None:
        raise ValueError("the model has no std head")
    model.eval()
    with torch.no_grad():
        x = torch.from_numpy(np.ascontiguousarray(x_val))
        emb = torch.cat([model.embed(x[i : i + 1024]) for i in range(0, len(x), 1024)])
        pred = model.net.out(emb)
    residual = pred - torch.from_numpy(np.asarray(y_val_scaled, dtype=np.float32))
    return fit_head(model.std_head, emb, residual, span_mm, seed)


def fit_head(
    head: StdHead,
    embedding: torch.Tensor,
    residual: torch.Tensor,
    span_mm: np.ndarray,
    seed: int = 0,
) -> dict[str, float]:
    """Fit a std head to residuals (scaled units) of rows with these embeddings; in place.

    A correlated head fits the correlation with the stds (the full 2 x 2 covariance's
    likelihood); the calibration factor scales the stds only.
    """
    torch.manual_seed(seed)
    # Start from the validation RMS, so the first steps are already sensible.
    with torch.no_grad():
        head.linear.weight.zero_()
        rms = residual.pow(2).mean(dim=0).sqrt()
        head.linear.bias.copy_(torch.log(torch.expm1(rms.clamp_min(1e-4))))
        if head.corr is not None:
            head.corr.weight.zero_()
            head.corr.bias.zero_()
    optimiser = torch.optim.Adam(head.parameters(), lr=1e-2)
    for _ in range(STEPS):
        optimiser.zero_grad()
        _gaussian_nll(
            residual, head.unit_std(embedding), head.correlation(embedding)[:, 0]
        ).backward()
        optimiser.step()
    with torch.no_grad():
        unit = head.unit_std(embedding).numpy().astype(np.float64)
        rho = (
            head.correlation(embedding)[:, 0].numpy().astype(np.float64)
            if head.correlated
            else None
        )
    span = np.asarray(span_mm, dtype=np.float64)
    # a correlation is the same in scaled units and in mm (each axis only scaled)
    m = mahalanobis(residual.numpy(), unit, np.zeros_like(unit), rho)
    c = calibration_factor(m)
    head.scale.copy_(torch.from_numpy((span * c).astype(np.float32)))
    std_mm = unit * span * c
    res_mm = residual.numpy() * span
    cover = ellipse_coverage(res_mm, std_mm, np.zeros_like(res_mm), rho)
    return {"calibration_factor": c, **{f"validation_{k}": v for k, v in cover.items()}}


def _gaussian_nll(residual: torch.Tensor, std: torch.Tensor, rho: torch.Tensor) -> torch.Tensor:
    """Mean negative log-likelihood (constant dropped) of 2-D residuals under N(0, S), S of
    stds ``std`` [B, 2] and correlation ``rho`` [B]."""
    log_det = torch.log(std).sum(dim=1) + 0.5 * torch.log(1.0 - rho * rho)
    return (log_det + 0.5 * _squared_distance(residual / std, rho)).mean()
