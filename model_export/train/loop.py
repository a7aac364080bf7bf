"""The training loop: AdamW, a one-cycle schedule, early stopping on validation error in mm.

The model reads raw feature rows, exactly as served (its input transforms are part of it),
so noise augmentation acts on what a client would send; without augmentation the transforms
that have no weights (:meth:`LocaliserNet.fixed`) are computed once per row, not every step.
After every epoch the whole state is saved when a ``state_path`` is given, and a new call with
the same configuration resumes.
"""

from __future__ import annotations

import copy
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import torch
from torch import nn
from tqdm.auto import tqdm

from model_export.bundle.checkpoint import load_state, save_state
from model_export.nets.localiser import LocaliserNet
from model_export.train.config import TrainConfig, TrainResult, resolve_device, seed_everything


class Augment(Protocol):
    """A change to training rows (:class:`~model_export.train.augment.NoiseAugmenter`): each epoch
    asks for its own with :meth:`for_epoch`, which then changes every batch of the epoch."""

    def __call__(self, x: np.ndarray, rng: np.random.Generator) -> np.ndarray: ...

    def for_epoch(self, rng: np.random.Generator, batch_shape: tuple[int, int]) -> Augment: ...


#: Largest cache of the training rows' weight-free transforms (the 5 mm store's 214,204 rows
#: of 64-antenna delay taps take 1.9 GB).
FIXED_CACHE_BYTES = 4 * 2**30


def fit(
    model: LocaliserNet,
    x: np.ndarray,
    y: np.ndarray,
    train_rows: np.ndarray,
    val_rows: np.ndarray,
    target_range_mm: np.ndarray,
    config: TrainConfig,
    desc: str = "train",
    augment: Augment | None = None,
    state_path: Path | None = None,
    tag: dict[str, Any] | None = None,
    x_val: np.ndarray | None = None,
) -> TrainResult:
    """Train ``model`` (raw features -> scaled targets) in place; best weights are restored.

    ``x`` holds raw features of every row (shared, never copied whole); ``target_range_mm``
    turns scaled residuals into millimetres for the validation error that drives early
    stopping. ``x_val``: the validation rows' features when they are not ``x[val_rows]``
    (noisy ones, for a network trained on noise). ``tag`` joins the configuration in the
    fingerprint of a resumable state.
    """
    seed_everything(config.seed)
    device = resolve_device(config.device)
    previous_threads = torch.get_num_threads()
    if config.threads > 0:
        torch.set_num_threads(config.threads)
    fingerprint = {**config.fingerprint(), **(tag or {}), "rows": int(len(train_rows))}
    try:
        loop = _Loop(model, x, y, train_rows, val_rows, target_range_mm, config, device, x_val)
        return loop.run(desc, augment, state_path, fingerprint)
    finally:
        torch.set_num_threads(previous_threads)  # the caller's process keeps its setting


class EuclideanLoss(nn.Module):
    """Mean distance between scaled estimates and targets, each axis weighed by its span in mm.

    The error reported (and early-stopped on) is the mean Euclidean distance; the squared
    error instead weighs a row 100 mm off a hundred times one 10 mm off, so a few hard rows
    (far from their neighbours, or with a weak line of sight) pull the fit away from the many.
    """

    weights: torch.Tensor

    def __init__(self, target_range_mm: np.ndarray) -> None:
        super().__init__()
        span = np.asarray(target_range_mm, dtype=np.float64)
        self.register_buffer("weights", torch.from_numpy(span / span.mean()).float())

    def forward(self, scaled: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        d = (scaled - target) * self.weights
        return torch.sqrt((d * d).sum(dim=1) + 1e-12).mean()


class _Loop:
    def __init__(
        self,
        model: LocaliserNet,
        x: np.ndarray,
        y: np.ndarray,
        train_rows: np.ndarray,
        val_rows: np.ndarray,
        target_range_mm: np.ndarray,
        config: TrainConfig,
        device: torch.device,
        x_val: np.ndarray | None = None,
    ) -> None:
        self.model = model.to(device)
        self.x, self.config, self.device = x, config, device
        self.yt = torch.from_numpy(np.ascontiguousarray(y, dtype=np.float32))
        self.train_rows = np.asarray(train_rows, dtype=np.int64)
        self.xv = x[np.asarray(val_rows)] if x_val is None else x_val
        self.yv = np.asarray(y[val_rows], dtype=np.float64)
        self.span = np.asarray(target_range_mm, dtype=np.float64)
        self.batch = min(config.batch_size, len(self.train_rows))
        self.steps = max(1, len(self.train_rows) // self.batch)
        # The std head is fitted after training, on held-out rows (train/uncertainty.py).
        params = [p for n, p in model.named_parameters() if not n.startswith("std_head.")]
        # fused: one kernel over every parameter, a faster step at every antenna count
        # (docs/decisions/003-training-defaults.md)
        self.optimiser = torch.optim.AdamW(
            params,
            lr=config.learning_rate,
            weight_decay=config.decay,
            fused=device.type in ("cpu", "cuda"),
        )
        self.scheduler: torch.optim.lr_scheduler.LRScheduler | None = None
        if config.schedule == "onecycle":
            self.scheduler = torch.optim.lr_scheduler.OneCycleLR(
                self.optimiser,
                max_lr=config.learning_rate,
                total_steps=config.schedule_epochs * self.steps,
            )
        self.loss_fn: Callable[[torch.Tensor, torch.Tensor], torch.Tensor] = nn.MSELoss()
        if config.loss == "euclidean":
            self.loss_fn = EuclideanLoss(self.span)
        # The validation rows never change: their weight-free transforms are computed once.
        self.val_fixed = self._fixed(self.xv, np.arange(len(self.xv)))
        self.train_fixed: torch.Tensor | None = None
        self.cached_rows = np.zeros(0, np.int64)

    @torch.no_grad()
    def _fixed(self, x: np.ndarray, rows: np.ndarray, batch: int = 1024) -> torch.Tensor:
        """:meth:`LocaliserNet.fixed` of ``x[rows]``, read ``batch`` rows at a time."""
        parts = [
            self.model.fixed(
                torch.from_numpy(np.ascontiguousarray(x[rows[i : i + batch]])).to(self.device)
            )
            for i in range(0, len(rows), batch)
        ]
        return torch.cat(parts)

    def cache_train_rows(self) -> None:
        """Compute the training rows' :meth:`LocaliserNet.fixed` once, when they fit in
        :data:`FIXED_CACHE_BYTES`: otherwise every step recomputes them
        (docs/decisions/003-training-defaults.md)."""
        width = int(self.val_fixed.shape[1])
        if len(self.train_rows) * width * 4 <= FIXED_CACHE_BYTES:
            self.cached_rows = np.unique(self.train_rows)
            self.train_fixed = self._fixed(self.x, self.cached_rows)

    @torch.no_grad()
    def val_error_mm(self) -> float:
        self.model.eval()
        pred = torch.cat(
            [
                self.model.scaled_fixed(self.val_fixed[i : i + 1024])
                for i in range(0, len(self.val_fixed), 1024)
            ]
        )
        pred_np = pred.cpu().numpy().astype(np.float64)
        return float(np.linalg.norm((pred_np - self.yv) * self.span, axis=1).mean())

    def batch_fixed(
        self, idx: np.ndarray, rng: np.random.Generator, augment: Augment | None
    ) -> torch.Tensor:
        """The weight-free transforms of training rows ``idx``, augmented if asked."""
        if augment is None and self.train_fixed is not None:
            return self.train_fixed[torch.from_numpy(np.searchsorted(self.cached_rows, idx))]
        xb_np = self.x[idx]
        if augment is not None:
            xb_np = augment(xb_np, rng)
        xb = torch.from_numpy(np.ascontiguousarray(xb_np)).to(self.device)
        with torch.no_grad():
            return self.model.fixed(xb)

    def epoch(self, order: np.ndarray, rng: np.random.Generator, augment: Augment | None) -> float:
        self.model.train()
        if augment is not None:
            augment = augment.for_epoch(rng, (self.batch, int(self.x.shape[1])))
        total, seen = 0.0, 0
        for s in range(self.steps):  # full batches only: BatchNorm needs two rows, OneCycle a count
            idx = np.sort(order[s * self.batch : (s + 1) * self.batch])
            fixed = self.batch_fixed(idx, rng, augment)
            yb = self.yt[idx].to(self.device)
            self.optimiser.zero_grad(set_to_none=True)
            loss = self.loss_fn(self.model.scaled_fixed(fixed), yb)
            loss.backward()
            self.optimiser.step()
            if self.scheduler is not None:
                self.scheduler.step()
            total += float(loss.detach()) * len(idx)
            seen += len(idx)
        return total / max(seen, 1)

    def run(
        self,
        desc: str,
        augment: Augment | None,
        state_path: Path | None,
        fingerprint: dict[str, Any],
    ) -> TrainResult:
        config = self.config
        if augment is None:
            self.cache_train_rows()
        rng = np.random.default_rng(config.seed)
        progress = _Progress()
        saved = load_state(state_path, fingerprint)
        if saved is not None:
            self._resume(saved, rng, progress)
        resumed = progress.epoch
        start = time.perf_counter() - (saved["seconds"] if saved is not None else 0.0)
        bar = tqdm(
            range(resumed + 1, config.schedule_epochs + 1),
            desc=desc,
            disable=not config.progress,
            unit="epoch",
            position=config.progress_position,
        )
        for epoch in bar:
            if progress.wait >= config.stop_patience:
                break
            t0 = time.perf_counter()
            train_loss = self.epoch(rng.permutation(self.train_rows), rng, augment)
            val_err = self.val_error_mm()
            progress.record(epoch, train_loss, val_err, time.perf_counter() - t0, self.model)
            bar.set_postfix(
                loss=f"{train_loss:.5f}", val_mm=f"{val_err:.1f}", best=f"{progress.best_err:.1f}"
            )
            if state_path is not None:
                self._save(state_path, fingerprint, progress, rng, time.perf_counter() - start)
        bar.close()
        if progress.best_state is not None:
            self.model.load_state_dict(progress.best_state)
        self.model.eval()
        return TrainResult(
            best_epoch=progress.best_epoch,
            epochs_run=len(progress.history),
            best_val_mean_error_mm=progress.best_err,
            seconds=time.perf_counter() - start,
            device=str(self.device),
            history=progress.history,
            resumed_from_epoch=resumed,
        )

    def _resume(self, saved: dict[str, Any], rng: np.random.Generator, progress: _Progress) -> None:
        """Take a saved state: weights, optimiser, schedule, RNGs and the early stopping's."""
        self.model.load_state_dict(saved["model"])
        self.optimiser.load_state_dict(saved["optimiser"])
        if self.scheduler is not None:
            self.scheduler.load_state_dict(saved["scheduler"])
        rng.bit_generator.state = saved["rng"]
        torch.set_rng_state(saved["torch_rng"])  # dropout masks
        progress.best_state, progress.best_err = saved["best_state"], saved["best_err"]
        progress.best_epoch, progress.wait = saved["best_epoch"], saved["wait"]
        progress.history, progress.epoch = saved["history"], saved["epoch"]

    def _save(
        self,
        path: Path,
        fingerprint: dict[str, Any],
        progress: _Progress,
        rng: np.random.Generator,
        seconds: float,
    ) -> None:
        save_state(
            {
                "fingerprint": fingerprint,
                "epoch": progress.epoch,
                "model": self.model.state_dict(),
                "optimiser": self.optimiser.state_dict(),
                "scheduler": self.scheduler.state_dict() if self.scheduler else None,
                "rng": rng.bit_generator.state,
                "torch_rng": torch.get_rng_state(),
                "best_state": progress.best_state,
                "best_err": progress.best_err,
                "best_epoch": progress.best_epoch,
                "wait": progress.wait,
                "history": progress.history,
                "seconds": seconds,
            },
            path,
        )


@dataclass
class _Progress:
    """The early stopping's record: the best weights so far and the epochs since them."""

    epoch: int = 0
    best_state: dict[str, Any] | None = None
    best_err: float = float("inf")
    best_epoch: int = 0
    wait: int = 0
    history: list[dict[str, float]] = field(default_factory=list)

    def record(
        self, epoch: int, train_loss: float, val_err: float, seconds: float, model: nn.Module
    ) -> None:
        self.epoch = epoch
        self.history.append(
            {
                "epoch": epoch,
                "train_loss": train_loss,
                "val_mean_error_mm": val_err,
                "seconds": seconds,
            }
        )
        if val_err < self.best_err:
            self.best_err, self.best_epoch, self.wait = val_err, epoch, 0
            self.best_state = copy.deepcopy(model.state_dict())
        else:
            self.wait += 1
