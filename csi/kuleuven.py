"""Reader and importer of the KU Leuven "Ultra Dense Indoor MaMIMO CSI" dataset layout.

The dataset ships one folder per scenario::

    <SCEN>_lab_LoS/antenna_positions.npy                  (64, 3) float, mm
    <SCEN>_lab_LoS/user_positions.npy                     (N, 3)  float, mm
    <SCEN>_lab_LoS/samples/channel_measurement_NNNNNN.npy (64, 100) complex

252,004 small files are slow to open one by one, so :func:`import_scenario` streams them once
into a :class:`csi.store.CsiStore` (resumable after an interruption) that everything reads.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from csi.geometry import ARRAY_NAMES, N_ANTENNAS, N_SUBCARRIERS, ArrayName, array_geometry
from csi.store import CsiStore, StoreError, StoreWriter

ANTENNA_FILE = "antenna_positions.npy"
USER_FILE = "user_positions.npy"
SAMPLES_DIR = "samples"


def sample_path(scenario_dir: Path, index: int) -> Path:
    return scenario_dir / SAMPLES_DIR / f"channel_measurement_{index:06d}.npy"


def load_sample(path: Path) -> np.ndarray:
    """One (64, 100) complex frame; :class:`StoreError` naming the file when it is unusable."""
    try:
        h = np.load(path)
    except FileNotFoundError:
        raise StoreError(f"missing sample {path}") from None
    except (OSError, ValueError) as exc:
        raise StoreError(f"cannot read {path}: {exc}") from None
    if h.shape != (N_ANTENNAS, N_SUBCARRIERS) or not np.iscomplexobj(h):
        raise StoreError(
            f"{path}: expected complex ({N_ANTENNAS}, {N_SUBCARRIERS}), got {h.dtype} {h.shape}"
        )
    if not np.isfinite(h).all():
        raise StoreError(f"{path}: contains NaN or Inf")
    return h.astype(np.complex64)


def infer_array(scenario_dir: Path, antenna_positions_mm: np.ndarray) -> ArrayName:
    """The array of a scenario: from its folder name (``ULA_lab_LoS``) or its geometry."""
    prefix = scenario_dir.name.split("_")[0].upper()
    if prefix in ARRAY_NAMES:
        return prefix
    for name in ARRAY_NAMES:
        if np.allclose(array_geometry(name).positions_mm, antenna_positions_mm, atol=1e-3):
            return name
    raise StoreError(f"{scenario_dir}: antenna positions match none of {', '.join(ARRAY_NAMES)}")


@dataclass(frozen=True)
class Scenario:
    """A scenario folder checked for the files every import needs."""

    path: Path
    array: ArrayName
    antenna_positions_mm: np.ndarray
    user_positions_mm: np.ndarray

    @classmethod
    def open(cls, path: Path | str) -> Scenario:
        path = Path(path)
        if not path.is_dir():
            raise StoreError(f"no scenario folder at {path}")
        for name in (ANTENNA_FILE, USER_FILE):
            if not (path / name).is_file():
                raise StoreError(f"{path} has no {name}")
        if not (path / SAMPLES_DIR).is_dir():
            raise StoreError(f"{path} has no {SAMPLES_DIR}/ folder")
        antennas = np.load(path / ANTENNA_FILE)
        users = np.load(path / USER_FILE)
        if antennas.shape != (N_ANTENNAS, 3):
            raise StoreError(f"{path / ANTENNA_FILE}: expected (64, 3), got {antennas.shape}")
        if users.ndim != 2 or users.shape[1] not in (2, 3):
            raise StoreError(f"{path / USER_FILE}: expected (N, 3), got {users.shape}")
        if not np.isfinite(users).all():
            raise StoreError(f"{path / USER_FILE}: contains NaN or Inf")
        return cls(path, infer_array(path, antennas), antennas, users.astype(np.float64))


def import_scenario(
    scenario_dir: Path | str,
    out: Path | str,
    *,
    limit: int | None = None,
    chunk: int = 1024,
    overwrite: bool = False,
    progress: Callable[[int], None] | None = None,
) -> CsiStore:
    """Stream a scenario's sample files into a store; re-running resumes an interrupted import."""
    scenario = Scenario.open(scenario_dir)
    users = scenario.user_positions_mm if limit is None else scenario.user_positions_mm[:limit]
    writer = StoreWriter(
        out,
        users,
        array=scenario.array,
        antennas=range(N_ANTENNAS),
        source="kuleuven",
        extra={"source_dir": str(scenario.path.resolve()), "grid": {"pitch_mm": 5.0}},
        overwrite=overwrite,
    )
    if progress and writer.rows_done:
        progress(writer.rows_done)
    for start in range(writer.rows_done, len(users), chunk):
        stop = min(start + chunk, len(users))
        block = np.stack([load_sample(sample_path(scenario.path, i)) for i in range(start, stop)])
        writer.write(start, block)
        if progress:
            progress(stop - start)
    return writer.commit()
