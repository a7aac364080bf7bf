"""Checkpoints: a trained model for ``hynn export``, and the training state for resuming.

``checkpoint.pt`` holds everything needed to rebuild the graph without the store (weights,
profile, TINTO map, a probe of raw test rows for the parity check). The training state
(``training-state.pt``, written after every epoch and removed when training ends) holds the
optimiser, schedule and RNG states so an interrupted ``hynn train`` continues where it stopped.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np
import torch

from csi.features import n_features
from model_export.build import new_model
from model_export.hynn import HyNN, LocaliserNet
from model_export.tinto import TintoMap, blur_stamp

CHECKPOINT_FILE = "checkpoint.pt"
TRAINING_STATE_FILE = "training-state.pt"


def save_checkpoint(
    model: LocaliserNet,
    path: Path,
    *,
    profile: str,
    n_antennas: int,
    layout: str,
    array: str,
    probe: np.ndarray,
) -> None:
    """Everything ``hynn export`` needs; ``probe``: raw rows the re-export checks parity on."""
    tinto = model.net.tinto if isinstance(model.net, HyNN) else None
    torch.save(
        {
            "state_dict": model.state_dict(),
            "profile": profile,
            "branches": model.net.branches,
            "n_features": n_features(n_antennas),
            "tinto_map": tinto.tinto_map.to_dict() if tinto is not None else None,
            "layout": layout,
            "n_antennas": n_antennas,
            "array": array,
            "probe": np.asarray(probe, dtype=np.float32),
        },
        path,
    )


def load_checkpoint(path: Path) -> tuple[LocaliserNet, dict[str, Any]]:
    ckpt = torch.load(path, map_location="cpu", weights_only=False)
    tmap = ckpt.get("tinto_map")
    tinto_map = None
    if tmap is not None:
        tinto_map = TintoMap(
            rows=np.asarray(tmap["rows"], dtype=np.int64),
            cols=np.asarray(tmap["cols"], dtype=np.int64),
            stamp=blur_stamp(),
            pixels=int(tmap["pixels"]),
        )
    model = new_model(
        ckpt["profile"], int(ckpt["n_antennas"]), ckpt["layout"], ckpt["branches"], tinto_map
    )
    model.load_state_dict(ckpt["state_dict"])
    return model.eval(), ckpt


def save_state(state: dict[str, Any], path: Path) -> None:
    """Write atomically: an interruption mid-write leaves the previous epoch's state."""
    tmp = path.with_name(path.name + ".partial")
    torch.save(state, tmp)
    os.replace(tmp, path)


def load_state(path: Path | None, fingerprint: dict[str, Any]) -> dict[str, Any] | None:
    """The saved training state when it belongs to the same run (same ``fingerprint``)."""
    if path is None or not path.is_file():
        return None
    state: dict[str, Any] = torch.load(path, map_location="cpu", weights_only=False)
    return state if state.get("fingerprint") == fingerprint else None
