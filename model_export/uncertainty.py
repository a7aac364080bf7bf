"""Per-frame uncertainty: the std head fitted and calibrated on held-out (validation) rows.

With the network frozen, a linear layer on the head's last hidden layer predicts per-axis
standard deviations by Gaussian likelihood of the validation residuals; one scale factor then
makes the 1- and 2-sigma ellipses hold their share of validation points (39.3 % and 86.5 % for
a 2-D Gaussian). The test split checks the result (:func:`ellipse_coverage`).
"""

from __future__ import annotations

import math

import numpy as np
import torch

from model_export.hynn import LocaliserNet

#: Share of a 2-D Gaussian inside its k-sigma ellipse: 1 - exp(-k^2 / 2).
EXPECTED_COVERAGE = {1: 1.0 - math.exp(-0.5), 2: 1.0 - math.exp(-2.0)}
STEPS = 300


def mahalanobis(pred_mm: np.ndarray, std_mm: np.ndarray, true_mm: np.ndarray) -> np.ndarray:
    """Per-row ``sqrt((dx/sx)^2 + (dy/sy)^2)`` of a diagonal Gaussian."""
    return np.sqrt((((pred_mm - true_mm) / std_mm) ** 2).sum(axis=1))


def ellipse_coverage(
    pred_mm: np.ndarray, std_mm: np.ndarray, true_mm: np.ndarray
) -> dict[str, float]:
    """Share of points inside the 1- and 2-sigma ellipses, beside the Gaussian's shares."""
    m = mahalanobis(pred_mm, std_mm, true_mm)
    out: dict[str, float] = {}
    for k, expected in EXPECTED_COVERAGE.items():
        out[f"within_{k}_sigma"] = float((m <= k).mean())
        out[f"expected_{k}_sigma"] = expected
    out["median_std_x_mm"] = float(np.median(std_mm[:, 0]))
    out["median_std_y_mm"] = float(np.median(std_mm[:, 1]))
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
    head = model.std_head
    torch.manual_seed(seed)
    model.eval()
    with torch.no_grad():
        x = torch.from_numpy(np.ascontiguousarray(x_val))
        emb = torch.cat([model.embed(x[i : i + 1024]) for i in range(0, len(x), 1024)])
        pred = model.net.out(emb)
    residual = pred - torch.from_numpy(np.asarray(y_val_scaled, dtype=np.float32))
    # Start from the validation RMS, so the first steps are already sensible.
    with torch.no_grad():
        head.linear.weight.zero_()
        rms = residual.pow(2).mean(dim=0).sqrt()
        head.linear.bias.copy_(torch.log(torch.expm1(rms.clamp_min(1e-4))))
    optimiser = torch.optim.Adam(head.linear.parameters(), lr=1e-2)
    for _ in range(STEPS):
        optimiser.zero_grad()
        s = head.unit_std(emb)
        nll = (torch.log(s) + 0.5 * (residual / s) ** 2).sum(dim=1).mean()
        nll.backward()
        optimiser.step()
    with torch.no_grad():
        unit = head.unit_std(emb).numpy().astype(np.float64)
    span = np.asarray(span_mm, dtype=np.float64)
    m = np.sqrt(((residual.numpy() / unit) ** 2).sum(axis=1))
    c = calibration_factor(m)
    head.scale.copy_(torch.from_numpy((span * c).astype(np.float32)))
    std_mm = unit * span * c
    res_mm = residual.numpy() * span
    cover = ellipse_coverage(res_mm, std_mm, np.zeros_like(res_mm))
    return {"calibration_factor": c, **{f"validation_{k}": v for k, v in cover.items()}}
