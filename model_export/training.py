"""Training loop: Adam on MSE of scaled targets, early stopping on validation error in mm."""

from __future__ import annotations

import copy
import random
import time
from dataclasses import dataclass, field

import numpy as np
import torch
from torch import nn
from tqdm.auto import tqdm


@dataclass(frozen=True)
class TrainConfig:
    epochs: int = 100
    batch_size: int = 128
    learning_rate: float = 1e-3
    patience: int = 10
    seed: int = 0
    device: str = "auto"
    progress: bool = True
    #: CPU threads for torch. One by default: on a shared 2-core box two OpenMP threads that
    #: spin while the other core is busy ran 8x slower per row than one (measured).
    threads: int = 1


@dataclass
class TrainResult:
    best_epoch: int
    epochs_run: int
    best_val_mean_error_mm: float
    seconds: float
    device: str
    history: list[dict[str, float]] = field(default_factory=list)


def resolve_device(device: str) -> torch.device:
    """``auto`` -> CUDA when present, else CPU; anything else is passed to torch."""
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        return torch.device(device)
    except RuntimeError as exc:
        raise ValueError(f"bad device {device!r}: {exc}") from None


def seed_everything(seed: int) -> None:
    """Python and torch RNGs (numpy code here takes explicit Generators)."""
    random.seed(seed)
    torch.manual_seed(seed)


@torch.no_grad()
def predict_scaled(
    net: nn.Module, x: torch.Tensor, device: torch.device, batch: int = 1024
) -> torch.Tensor:
    """Eval-mode predictions in chunks (inputs may live on the CPU, outputs come back there)."""
    net.eval()
    outs = [net(x[i : i + batch].to(device)).cpu() for i in range(0, len(x), batch)]
    return torch.cat(outs)


def fit(
    net: nn.Module,
    x: np.ndarray,
    y: np.ndarray,
    train_rows: np.ndarray,
    val_rows: np.ndarray,
    target_range_mm: np.ndarray,
    config: TrainConfig,
    desc: str = "train",
) -> TrainResult:
    """Train ``net`` (scaled features -> scaled targets) in place; best weights are restored.

    ``x``/``y`` are scaled features and targets of every row (shared, never copied whole);
    ``target_range_mm`` turns scaled residuals into millimetres for the validation error that
    drives early stopping and the progress bar.
    """
    seed_everything(config.seed)
    device = resolve_device(config.device)
    previous_threads = torch.get_num_threads()
    if config.threads > 0:
        torch.set_num_threads(config.threads)
    try:
        return _fit(net, x, y, train_rows, val_rows, target_range_mm, config, desc, device)
    finally:
        torch.set_num_threads(previous_threads)  # the caller's process keeps its setting


def _fit(
    net: nn.Module,
    x: np.ndarray,
    y: np.ndarray,
    train_rows: np.ndarray,
    val_rows: np.ndarray,
    target_range_mm: np.ndarray,
    config: TrainConfig,
    desc: str,
    device: torch.device,
) -> TrainResult:
    net.to(device)
    xt = torch.from_numpy(np.ascontiguousarray(x, dtype=np.float32))
    yt = torch.from_numpy(np.ascontiguousarray(y, dtype=np.float32))
    train_idx = torch.from_numpy(np.asarray(train_rows, dtype=np.int64))
    xv = xt[torch.from_numpy(np.asarray(val_rows, dtype=np.int64))]
    yv = np.asarray(y[val_rows], dtype=np.float64)
    span = np.asarray(target_range_mm, dtype=np.float64)
    optimiser = torch.optim.Adam(net.parameters(), lr=config.learning_rate)
    loss_fn = nn.MSELoss()
    generator = torch.Generator().manual_seed(config.seed)
    n = len(train_idx)
    batch = min(config.batch_size, n)
    best_state, best_err, best_epoch, wait = None, float("inf"), 0, 0
    history: list[dict[str, float]] = []
    start = time.perf_counter()
    bar = tqdm(range(1, config.epochs + 1), desc=desc, disable=not config.progress, unit="epoch")
    epoch = 0
    for epoch in bar:
        net.train()
        order = train_idx[torch.randperm(n, generator=generator)]
        total, seen = 0.0, 0
        for i in range(0, n, batch):
            idx = order[i : i + batch]
            if len(idx) < 2:  # BatchNorm needs two rows
                continue
            xb, yb = xt[idx].to(device), yt[idx].to(device)
            optimiser.zero_grad(set_to_none=True)
            loss = loss_fn(net(xb), yb)
            loss.backward()
            optimiser.step()
            total += float(loss.detach()) * len(idx)
            seen += len(idx)
        pred = predict_scaled(net, xv, device).numpy().astype(np.float64)
        residual_mm = (pred - yv) * span  # min-max offsets cancel in a residual
        val_err = float(np.linalg.norm(residual_mm, axis=1).mean())
        train_loss = total / max(seen, 1)
        history.append({"epoch": epoch, "train_loss": train_loss, "val_mean_error_mm": val_err})
        if val_err < best_err:
            best_err, best_epoch, wait = val_err, epoch, 0
            best_state = copy.deepcopy(net.state_dict())
        else:
            wait += 1
        bar.set_postfix(loss=f"{train_loss:.5f}", val_mm=f"{val_err:.1f}", best=f"{best_err:.1f}")
        if wait >= config.patience:
            break
    bar.close()
    if best_state is not None:
        net.load_state_dict(best_state)
    net.eval()
    return TrainResult(
        best_epoch=best_epoch,
        epochs_run=epoch,
        best_val_mean_error_mm=best_err,
        seconds=time.perf_counter() - start,
        device=str(device),
        history=history,
    )
