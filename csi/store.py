"""The compact on-disk CSI store every part of the project reads, whatever made it.

A store is a directory::

    csi.npy         complex64 [N, A, 100]   memory-mapped, never loaded whole
    positions.npy   float64   [N, 2 or 3]   mm, dataset frame
    manifest.json   source, array, antenna indices, grid, seed, checksums, ...

It is written into ``<dir>.partial/`` and renamed to ``<dir>`` only once every row is in and the
checksums are recorded, so an interrupted run never leaves a store that looks complete. A writer
re-opened on the same ``.partial`` directory resumes after the last committed row.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import shutil
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.lib.format import open_memmap

from csi.features import FeatureLayout, to_features
from csi.geometry import N_SUBCARRIERS, ArrayName, antenna_indices

STORE_FORMAT = "hynn-csi-store"
STORE_VERSION = 1
CSI_FILE = "csi.npy"
POSITIONS_FILE = "positions.npy"
#: Every directory this project writes (a store, a model bundle) describes itself in this file.
MANIFEST_FILE = "manifest.json"
_PROGRESS_FILE = "progress.json"


class StoreError(Exception):
    """A store (or the data going into one) is missing, incomplete or malformed."""


def sha256_file(path: Path, chunk_bytes: int = 1 << 22) -> str:
    """Streaming sha256 of a file (stores can be tens of GB)."""
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk_bytes):
            digest.update(block)
    return digest.hexdigest()


def npy_sha256(array: np.ndarray, chunk_rows: int = 1024) -> str:
    """The sha256 of the ``.npy`` file :func:`numpy.save` writes for ``array`` (a memory map's
    rows, say), without writing it: a part of a store checksummed as a store of its own."""
    header = io.BytesIO()
    np.lib.format.write_array_header_1_0(header, np.lib.format.header_data_from_array_1_0(array))
    digest = hashlib.sha256(header.getvalue())
    for start in range(0, len(array), chunk_rows):
        digest.update(np.ascontiguousarray(array[start : start + chunk_rows]).tobytes())
    return digest.hexdigest()


def partial_path(path: Path) -> Path:
    return path.with_name(path.name + ".partial")


class StoreWriter:
    """Fills a new store row block by row block; :meth:`commit` makes it visible.

    ``StoreWriter(out, positions_mm, ...)`` creates ``out.partial`` or, when one from an interrupted
    run with the same shape exists, resumes it: :attr:`rows_done` says where to continue.
    """

    def __init__(
        self,
        out: Path | str,
        positions_mm: np.ndarray,
        *,
        array: ArrayName,
        antennas: Sequence[int],
        source: str,
        extra: dict[str, Any] | None = None,
        overwrite: bool = False,
    ) -> None:
        self.out = Path(out)
        self.tmp = partial_path(self.out)
        positions = np.asarray(positions_mm, dtype=np.float64)
        if positions.ndim != 2 or positions.shape[1] not in (2, 3) or len(positions) == 0:
            raise StoreError(f"positions must be [N, 2 or 3] with N > 0, got {positions.shape}")
        if not np.isfinite(positions).all():
            raise StoreError("positions contain NaN or Inf")
        if self.out.exists():
            if not overwrite:
                raise StoreError(f"{self.out} already exists (pass overwrite to replace it)")
            shutil.rmtree(self.out)
        self.n = len(positions)
        self.antennas = tuple(int(a) for a in antennas)
        shape = (self.n, len(self.antennas), N_SUBCARRIERS)
        self._meta: dict[str, Any] = {
            "format": STORE_FORMAT,
            "version": STORE_VERSION,
            "source": source,
            "array": array,
            "antenna_indices": list(self.antennas),
            "n_positions": self.n,
            "n_subcarriers": N_SUBCARRIERS,
            "position_columns": int(positions.shape[1]),
            **(extra or {}),
        }
        self.rows_done = self._resume(shape, positions)
        if self.rows_done == 0:
            shutil.rmtree(self.tmp, ignore_errors=True)
            self.tmp.mkdir(parents=True)
            np.save(self.tmp / POSITIONS_FILE, positions)
            self._csi = open_memmap(self.tmp / CSI_FILE, mode="w+", dtype=np.complex64, shape=shape)
            self._save_progress()

    def _resume(self, shape: tuple[int, ...], positions: np.ndarray) -> int:
        progress = self.tmp / _PROGRESS_FILE
        if not progress.exists():
            return 0
        try:
            state = json.loads(progress.read_text())
            old_positions = np.load(self.tmp / POSITIONS_FILE)
            csi = open_memmap(self.tmp / CSI_FILE, mode="r+")
        except (OSError, ValueError):
            return 0
        same = (
            state.get("meta") == self._meta
            and csi.shape == shape
            and csi.dtype == np.complex64
            and np.array_equal(old_positions, positions)
        )
        if not same:
            return 0
        self._csi = csi
        return int(state["rows_done"])

    def _save_progress(self) -> None:
        tmp = self.tmp / (_PROGRESS_FILE + ".tmp")
        tmp.write_text(json.dumps({"rows_done": self.rows_done, "meta": self._meta}))
        os.replace(tmp, self.tmp / _PROGRESS_FILE)

    def write(self, start: int, csi: np.ndarray) -> None:
        """Write rows ``start .. start + len(csi)``; rows must arrive in order."""
        block = np.asarray(csi)
        if start != self.rows_done:
            raise StoreError(
                f"rows must be written in order: expected row {self.rows_done}, got {start}"
            )
        if block.shape[1:] != self._csi.shape[1:] or start + len(block) > self.n:
            raise StoreError(
                f"block of shape {block.shape} at row {start} does not fit "
                f"a store of {self._csi.shape}"
            )
        if not np.isfinite(block).all():
            raise StoreError(f"CSI rows {start}..{start + len(block) - 1} contain NaN or Inf")
        self._csi[start : start + len(block)] = block
        self._csi.flush()
        self.rows_done = start + len(block)
        self._save_progress()

    def prefix_sha256(self, rows: int) -> dict[str, str]:
        """The checksums a store of the first ``rows`` rows alone would record."""
        positions = np.load(self.tmp / POSITIONS_FILE, mmap_mode="r")
        return {
            CSI_FILE: npy_sha256(self._csi[:rows]),
            POSITIONS_FILE: npy_sha256(positions[:rows]),
        }

    def commit(self, extra: dict[str, Any] | None = None) -> CsiStore:
        """Checksum the files, write the manifest (with ``extra``, entries known only once every
        row is in) and move the store into place."""
        if self.rows_done != self.n:
            raise StoreError(f"store incomplete: {self.rows_done} of {self.n} rows written")
        self._csi.flush()
        del self._csi
        manifest = {**self._meta, **(extra or {})}
        manifest["sha256"] = {
            CSI_FILE: sha256_file(self.tmp / CSI_FILE),
            POSITIONS_FILE: sha256_file(self.tmp / POSITIONS_FILE),
        }
        (self.tmp / _PROGRESS_FILE).unlink()
        (self.tmp / MANIFEST_FILE).write_text(json.dumps(manifest, indent=2) + "\n")
        os.replace(self.tmp, self.out)
        return CsiStore.open(self.out)


@dataclass(frozen=True)
class CsiStore:
    """Read-only view of a complete store, with fast random access through memory maps."""

    path: Path
    manifest: dict[str, Any]
    csi: np.ndarray  # memmap complex64 [N, A, 100]
    positions_mm: np.ndarray  # [N, 2 or 3]

    @classmethod
    def open(cls, path: Path | str) -> CsiStore:
        path = Path(path)
        if not path.is_dir():
            hint = " (an interrupted run left it incomplete)" if partial_path(path).exists() else ""
            raise StoreError(f"no CSI store at {path}{hint}")
        try:
            manifest = json.loads((path / MANIFEST_FILE).read_text())
        except FileNotFoundError:
            raise StoreError(f"{path} has no {MANIFEST_FILE}: not a complete store") from None
        except json.JSONDecodeError as exc:
            raise StoreError(f"{path / MANIFEST_FILE} is not valid JSON: {exc}") from None
        if manifest.get("format") != STORE_FORMAT or manifest.get("version") != STORE_VERSION:
            raise StoreError(f"{path} is not a version {STORE_VERSION} {STORE_FORMAT}")
        try:
            csi = np.load(path / CSI_FILE, mmap_mode="r")
            positions = np.load(path / POSITIONS_FILE)
        except (OSError, ValueError) as exc:
            raise StoreError(f"cannot read the arrays of {path}: {exc}") from None
        n, a = manifest["n_positions"], len(manifest["antenna_indices"])
        if csi.shape != (n, a, N_SUBCARRIERS) or csi.dtype != np.complex64:
            raise StoreError(
                f"{path / CSI_FILE} has {csi.shape} {csi.dtype}, manifest says ({n}, {a}, 100)"
            )
        if positions.shape[0] != n:
            raise StoreError(f"{path / POSITIONS_FILE} has {positions.shape[0]} rows, expected {n}")
        return cls(path=path, manifest=manifest, csi=csi, positions_mm=positions)

    def __len__(self) -> int:
        return int(self.csi.shape[0])

    @property
    def array(self) -> ArrayName:
        return self.manifest["array"]

    @property
    def antenna_indices(self) -> tuple[int, ...]:
        return tuple(self.manifest["antenna_indices"])

    @property
    def xy_mm(self) -> np.ndarray:
        """Positions (N, 2): the x-y plane the models estimate."""
        return self.positions_mm[:, :2]

    def columns_for(self, n_antennas: int) -> np.ndarray:
        """Positions along this store's antenna axis of the paper's ``n_antennas`` subset."""
        wanted = antenna_indices(self.array, n_antennas)
        held = {a: i for i, a in enumerate(self.antenna_indices)}
        missing = [a for a in wanted if a not in held]
        if missing:
            raise StoreError(
                f"{self.path} holds antennas {list(self.antenna_indices)}, "
                f"not the {n_antennas}-antenna subset (missing {missing})"
            )
        return np.array([held[a] for a in wanted])

    def frames(self, rows: np.ndarray | slice, n_antennas: int | None = None) -> np.ndarray:
        """Complex CSI of some rows, optionally cut to the paper's ``n_antennas`` subset."""
        h = np.asarray(self.csi[rows])
        if n_antennas is None:
            return h
        columns = self.columns_for(n_antennas)
        return h if np.array_equal(columns, np.arange(h.shape[1])) else h[:, columns]

    def features(
        self, rows: np.ndarray | slice, n_antennas: int, layout: FeatureLayout = "polar"
    ) -> np.ndarray:
        """Feature vectors (float32) of some rows for the ``n_antennas`` subset."""
        return to_features(self.frames(rows, n_antennas), layout)

    def verify(self) -> None:
        """Recompute the checksums; raise :class:`StoreError` on any mismatch."""
        for name, expected in self.manifest.get("sha256", {}).items():
            actual = sha256_file(self.path / name)
            if actual != expected:
                raise StoreError(f"{self.path / name}: sha256 {actual} does not match the manifest")
