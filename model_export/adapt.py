"""Adapting a trained bundle to a site with its survey: fine-tuning, the store as a regulariser.

A survey is a few dozen labelled frames: too few to train a network, enough to move one. The
clean network's weights (not its input transforms, not its std head) are fine-tuned on the
survey's frames together with batches of the synthetic store the bundle was trained on, whose
loss keeps the network a localiser over the whole area rather than a lookup of the surveyed
points. The std head is then refitted on the store's validation rows as in training (so the
bundle states the error it has where it can be measured), the noise expert and the gate are
kept, and the bundle is written as ``hynn train`` writes one, with ``training.adapted`` saying
how. Whether it now fits the site is for :mod:`model_export.evaluate.site_check` on survey
points the adaptation did not see.

The refitted std head states the error the network has on synthetic rows, which on a real site
is several times too small. With ``site_folds`` the survey is cut into contiguous blocks along
the route; for each block a copy of the network is fine-tuned on the other blocks and its
error on the held-out block measured against its own stated ellipses, and the std head's scale
is multiplied by the one factor that makes those ellipses hold their share (the same rule as
the validation calibration). The bundle then states the error it has on the site's unseen
points, which is what the session filter weighs the fixes by; the blocks' errors are also the
adaptation's cross-validated error, recorded in the manifest.
"""

from __future__ import annotations

import copy
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn
from tqdm.auto import tqdm

from csi.bundle import BundleError, BundleManifest
from csi.calibration import Survey, contiguous_folds
from csi.store import CsiStore
from model_export.bundle.checkpoint import CHECKPOINT_FILE, load_checkpoint
from model_export.bundle.provenance import git_commit
from model_export.evaluate.site_check import bundle_features
from model_export.nets.localiser import LocaliserNet, NoiseGatedLocaliser
from model_export.pipeline import _write_bundle
from model_export.train.prepare import Prepared, prepare
from model_export.train.uncertainty import calibration_factor, fit_std_head, mahalanobis

DEFAULT_STEPS = 300
DEFAULT_LEARNING_RATE = 2e-4
#: The survey's share of each step's loss (the rest: a batch of the synthetic store).
DEFAULT_SURVEY_WEIGHT = 0.5
#: Contiguous blocks of the survey that calibrate the stated error on the site (0: none).
DEFAULT_SITE_FOLDS = 2
STORE_BATCH = 128


def adapt_bundle(
    bundle: Path | str,
    survey: Survey,
    store: CsiStore,
    out_dir: Path | str,
    *,
    steps: int = DEFAULT_STEPS,
    learning_rate: float = DEFAULT_LEARNING_RATE,
    survey_weight: float = DEFAULT_SURVEY_WEIGHT,
    seed: int = 0,
    site_folds: int = DEFAULT_SITE_FOLDS,
    int8: bool = True,
) -> Path:
    """Fine-tune ``bundle``'s clean network on ``survey`` with ``store`` as the regulariser and
    write the result to ``out_dir/<bundle name>/``; ``store`` is the one it was trained on."""
    bundle = Path(bundle)
    _check_arguments(steps, survey_weight, site_folds, len(survey.positions_mm))
    manifest = BundleManifest.load(bundle)
    trained = manifest.training
    if trained.get("store", {}).get("manifest") != store.manifest:
        raise ValueError(f"{bundle} was not trained on the store {store.path}")
    ckpt_path = bundle / CHECKPOINT_FILE
    if not ckpt_path.is_file():
        raise BundleError(f"{bundle} has no {CHECKPOINT_FILE} to adapt")
    t0 = time.perf_counter()
    model, ckpt = load_checkpoint(ckpt_path)
    clean = model.clean if isinstance(model, NoiseGatedLocaliser) else model
    prep = prepare(
        store,
        int(ckpt["n_antennas"]),
        split=trained["split"]["name"],
        seed=int(trained["seed"]),
        layout=manifest.feature_layout,
    )
    x_survey, xy = bundle_features(manifest, survey), survey.positions_mm[:, :2]
    before = _survey_error_mm(clean, x_survey, xy)
    tune = _Tuning(steps, learning_rate, survey_weight, seed)
    losses, uncertainty, site = _adapt(clean, prep, x_survey, xy, tune, site_folds)
    after = _survey_error_mm(clean, x_survey, xy)
    training: dict[str, Any] = dict(trained)
    training["uncertainty"] = uncertainty
    training["adapted"] = {
        "from": str(bundle),
        "survey_frames": len(x_survey),
        "steps": steps,
        "learning_rate": learning_rate,
        "survey_weight": survey_weight,
        "seed": seed,
        "survey_error_mm_before": before,
        "survey_error_mm_after": after,
        "site_cross_validation": site,
        "final_loss": losses[-1],
        "seconds": time.perf_counter() - t0,
        "code": git_commit(),
    }
    training["timings_s"] = timings = dict(trained.get("timings_s", {}))
    out = Path(out_dir) / bundle.name
    out.mkdir(parents=True, exist_ok=True)
    return _write_bundle(
        model,
        prep,
        out,
        training,
        profile=ckpt["profile"],
        int8=int8,
        started=t0,
        earlier_s=float(timings.get("total", 0.0)),
    )


@dataclass(frozen=True)
class _Tuning:
    steps: int
    learning_rate: float
    survey_weight: float
    seed: int
    #: A progress bar every fine-tuning step advances (None: none).
    bar: Any = None


def _adapt(
    clean: LocaliserNet,
    prep: Prepared,
    x_survey: np.ndarray,
    xy_mm: np.ndarray,
    tune: _Tuning,
    site_folds: int,
) -> tuple[list[float], dict[str, Any], dict[str, Any] | None]:
    """Fine-tune ``clean`` on the whole survey and refit its std head, scaled to the site when
    ``site_folds``: the losses, the uncertainty record and the site's cross-validation."""
    site = None
    with tqdm(total=tune.steps * (1 + site_folds), desc="adapting", unit="step") as bar:
        tune = replace(tune, bar=bar)
        if site_folds:
            site = _site_calibration(clean, prep, x_survey, xy_mm, site_folds, tune)
        losses = _fine_tune(clean, prep, x_survey, xy_mm, tune)
    val = prep.split.val
    uncertainty = fit_std_head(clean, prep.x[val], prep.y[val], prep.target_span_mm, tune.seed)
    if site is not None and clean.std_head is not None:
        clean.std_head.scale.mul_(site["std_factor"])
        uncertainty["site_std_factor"] = site["std_factor"]
    return losses, uncertainty, site


def _check_arguments(steps: int, survey_weight: float, site_folds: int, frames: int) -> None:
    if not 0.0 < survey_weight <= 1.0:
        raise ValueError(f"survey_weight must be in (0, 1], got {survey_weight}")
    if steps < 1:
        raise ValueError(f"steps must be at least 1, got {steps}")
    if site_folds and not 2 <= site_folds <= frames // 2:
        raise ValueError(
            f"site_folds must be 0 or 2..{frames // 2} (blocks of at least two survey frames), "
            f"got {site_folds}"
        )


def _site_calibration(
    clean: LocaliserNet,
    prep: Prepared,
    x_survey: np.ndarray,
    xy_mm: np.ndarray,
    folds: int,
    tune: _Tuning,
) -> dict[str, Any]:
    """Contiguous cross-validation of the adaptation along the survey: each block's error
    when adapted on the others, and the factor on the std that makes the blocks' errors fit
    their stated ellipses."""
    val = prep.split.val
    distances, errors = [], []
    for block in contiguous_folds(len(x_survey), folds):
        rest = np.setdiff1d(np.arange(len(x_survey)), block)
        model = copy.deepcopy(clean)
        _fine_tune(model, prep, x_survey[rest], xy_mm[rest], tune)
        fit_std_head(model, prep.x[val], prep.y[val], prep.target_span_mm, tune.seed)
        pred, std, corr = _predict_with_std(model, x_survey[block])
        distances.append(mahalanobis(pred, std, xy_mm[block], corr))
        errors.append(float(np.linalg.norm(pred - xy_mm[block], axis=1).mean()))
    return {
        "folds": folds,
        "block_error_mm": errors,
        "mean_error_mm": float(np.mean(errors)),
        "std_factor": calibration_factor(np.concatenate(distances)),
    }


@torch.no_grad()
def _predict_with_std(
    model: LocaliserNet, x: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """Positions, stated per-axis stds (mm) and x-y correlations of ``model`` on ``x``."""
    model.eval()
    out = model(torch.from_numpy(np.ascontiguousarray(x)))
    if not isinstance(out, tuple):
        raise BundleError("the bundle's network has no std head to calibrate on the site")
    arrays = [o.numpy().astype(np.float64) for o in out]
    corr = arrays[2][:, 0] if len(arrays) > 2 else None
    return arrays[0], arrays[1], corr


@torch.no_grad()
def _survey_error_mm(model: LocaliserNet, x: np.ndarray, xy_mm: np.ndarray) -> float:
    model.eval()
    out = model(torch.from_numpy(np.ascontiguousarray(x)))
    pred = (out[0] if isinstance(out, tuple) else out).numpy().astype(np.float64)
    return float(np.linalg.norm(pred - xy_mm, axis=1).mean())


def _fine_tune(
    model: LocaliserNet, prep: Prepared, x_survey: np.ndarray, xy_mm: np.ndarray, tune: _Tuning
) -> list[float]:
    """AdamW on the network's weights: each step the survey's loss and a batch of the store's
    training rows."""
    steps, learning_rate, survey_weight, seed = (
        tune.steps, tune.learning_rate, tune.survey_weight, tune.seed,
    )  # fmt: skip
    x_store, store_rows = prep.x, prep.split.train
    y_store = prep.y
    y_survey = prep.target_scaler.transform(xy_mm).astype(np.float32)
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    params = [p for n, p in model.net.named_parameters()]
    optimiser = torch.optim.AdamW(params, lr=learning_rate, weight_decay=0.0)
    loss_fn = nn.MSELoss()
    xs = torch.from_numpy(np.ascontiguousarray(x_survey))
    ys = torch.from_numpy(y_survey)
    fixed_survey = model.fixed(xs).detach()
    yt = torch.from_numpy(np.ascontiguousarray(y_store, dtype=np.float32))
    losses = []
    model.train()
    for _ in range(steps):
        rows = rng.choice(store_rows, size=min(STORE_BATCH, len(store_rows)), replace=False)
        xb = torch.from_numpy(np.ascontiguousarray(x_store[rows]))
        with torch.no_grad():
            fixed_store = model.fixed(xb)
        optimiser.zero_grad()
        loss = survey_weight * loss_fn(model.scaled_fixed(fixed_survey), ys) + (
            1.0 - survey_weight
        ) * loss_fn(model.scaled_fixed(fixed_store), yt[rows])
        loss.backward()
        optimiser.step()
        losses.append(loss.item())
        if tune.bar is not None:
            tune.bar.update(1)
    model.eval()
    return losses
