"""The noise expert: a second network trained on the paper's noise, and the gate in front of it.

A network trained on clean rows reads the phase of every element, which the paper's 'medium'
and 'high' noise destroy; one trained on noisy rows is much worse on clean rows. A frame shows
which case it is: the share of its energy away from the line-of-sight delay taps
(:class:`~model_export.nets.inputs.DelaySpread`) is far lower on clean frames than with the
paper's 'low' noise (docs/decisions/003-training-defaults.md). So a bundle carries both
networks and the threshold, fitted here on training rows, picks one per frame inside the graph.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import torch

from csi.noise import NOISE_LEVELS
from model_export.nets.inputs import DelaySpread
from model_export.nets.localiser import LocaliserNet, NoiseGatedLocaliser, StdHead
from model_export.train.augment import NoiseAugmenter, modulus_range, noisy_rows
from model_export.train.config import TrainConfig
from model_export.train.prepare import Prepared
from model_export.train.training import train_model
from model_export.train.uncertainty import fit_std_head

#: Training rows the gate's threshold is fitted on.
THRESHOLD_ROWS = 2048


@torch.no_grad()
def delay_spread(spread: DelaySpread, raw: np.ndarray, batch: int = 1024) -> np.ndarray:
    """The gate's statistic of raw feature rows (float64 [N])."""
    out = [
        spread(torch.from_numpy(np.ascontiguousarray(raw[i : i + batch]))).numpy()
        for i in range(0, len(raw), batch)
    ]
    return np.concatenate(out).astype(np.float64)


def fit_threshold(clean: np.ndarray, noisy: np.ndarray) -> float:
    """Midway (geometric mean) between the clean rows' 99.9th percentile and the noisy rows'
    0.1th: the statistic spans decades, so a ratio is the fair middle."""
    hi_clean = float(np.percentile(clean, 99.9))
    lo_noisy = float(np.percentile(noisy, 0.1))
    return float(np.sqrt(max(hi_clean, 1e-9) * max(lo_noisy, 1e-9)))


def validate_levels(levels: Sequence[str]) -> tuple[str, ...]:
    levels = tuple(levels)
    bad = [level for level in levels if level not in NOISE_LEVELS or level == "none"]
    if bad or not levels:
        noisy = ", ".join(level for level in NOISE_LEVELS if level != "none")
        raise ValueError(f"noise expert levels must be some of {noisy}, got {list(levels)}")
    return levels


def fit_gate(
    prep: Prepared, levels: Sequence[str], seed: int = 0
) -> tuple[DelaySpread, float, dict[str, float]]:
    """The gate's statistic and its threshold, from clean training rows and the same rows
    with the lowest of ``levels``; also the spreads the threshold was fitted on."""
    spread = DelaySpread(prep.layout, prep.n_antennas)
    train = prep.split.train
    rows = np.sort(
        np.random.default_rng(seed).choice(train, min(THRESHOLD_ROWS, len(train)), replace=False)
    )
    lowest = min(validate_levels(levels), key=lambda level: NOISE_LEVELS[level])
    clean = delay_spread(spread, prep.x[rows])
    noisy = delay_spread(spread, noisy_rows(prep, rows, lowest, seed))
    spreads = {
        "clean_p99.9": float(np.percentile(clean, 99.9)),
        "clean_max": float(clean.max()),
        f"{lowest}_p0.1": float(np.percentile(noisy, 0.1)),
        f"{lowest}_min": float(noisy.min()),
    }
    return spread, fit_threshold(clean, noisy), spreads


def train_noise_expert(
    prep: Prepared,
    clean: LocaliserNet,
    profile: str,
    config: TrainConfig,
    levels: Sequence[str],
    state_path: Path | None = None,
) -> tuple[NoiseGatedLocaliser, dict[str, Any]]:
    """Train the expert on ``levels`` (each row one drawn level), gate it with ``clean``.

    The expert's early stopping and its std calibration use the validation rows with the same
    noise (seeded), so its validation error is the one it will meet. Returns the gated model
    and what the manifest records about the expert and the gate.
    """
    levels = validate_levels(levels)
    val, train = prep.split.val, prep.split.train
    span = modulus_range(prep.x, prep.layout, train)
    x_val = NoiseAugmenter(prep.layout, span, levels)(
        prep.x[val], np.random.default_rng(config.seed + 1)
    )
    # the clean network's epochs (defaults.DEFAULT_EPOCHS unless given)
    expert_config = replace(config, augment=levels).for_antennas(prep.n_antennas)
    branches = clean.net.branches
    expert, result = train_model(prep, profile, expert_config, branches, state_path, x_val)
    if clean.std_head is not None and expert.std_head is not None and not clean.std_head.correlated:
        # a bundle from before the correlation output: both networks answer alike
        expert.std_head = StdHead(expert.std_head.linear.in_features, correlated=False)
    x_std, y_std = x_val, prep.y[val]
    if len(prep.split.val_blocked):  # the std head learns blocked frames too (Split.std_rows)
        blocked = prep.split.val_blocked
        noisy = NoiseAugmenter(prep.layout, span, levels)(
            prep.x[blocked], np.random.default_rng(config.seed + 2)
        )
        x_std, y_std = np.concatenate([x_val, noisy]), prep.y[prep.split.std_rows]
    uncertainty = fit_std_head(expert, x_std, y_std, prep.target_span_mm, config.seed)

    spread, threshold, spreads = fit_gate(prep, levels, config.seed)
    info = {
        "levels": list(levels),
        "threshold": threshold,
        "spread": spreads,
        "epochs_max": expert_config.epochs,
        "epochs_run": result.epochs_run,
        "best_epoch": result.best_epoch,
        "best_val_mean_error_mm": result.best_val_mean_error_mm,
        "history": result.history,
        "uncertainty": uncertainty,
        "train_seconds": result.seconds,
    }
    return NoiseGatedLocaliser(spread, clean, expert, threshold), info
