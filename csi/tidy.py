"""The paper's tidy table: one row per position, ``A1S1Mod, A1S1Arg, ..., PositionX, PositionY``.

Modulus and argument (radians) per antenna and subcarrier, antenna-major, positions in mm; the
paper's authors published their route data in exactly this layout, so tables can be exchanged
with them. Values are written with 9 significant digits, which round-trips float32 exactly.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np

from csi.features import feature_names, from_features
from csi.geometry import N_SUBCARRIERS, ArrayName, antenna_indices
from csi.store import CsiStore, StoreError, StoreWriter

POSITION_COLUMNS = ("PositionX", "PositionY")


def header(n_antennas: int) -> list[str]:
    return [*feature_names(n_antennas, "polar"), *POSITION_COLUMNS]


def write_tidy_csv(
    path: Path | str,
    store: CsiStore,
    n_antennas: int,
    *,
    chunk: int = 512,
    progress: Callable[[int], None] | None = None,
) -> None:
    """Write a store's rows for the paper's ``n_antennas`` subset as a tidy CSV (atomically)."""
    path = Path(path)
    tmp = path.with_name(path.name + ".partial")
    n_cols = 2 * n_antennas * N_SUBCARRIERS + 2
    row_format = ",".join(["%.9g"] * n_cols)
    with open(tmp, "w") as f:
        f.write(",".join(header(n_antennas)) + "\n")
        for start in range(0, len(store), chunk):
            rows = slice(start, min(start + chunk, len(store)))
            table = np.concatenate(
                [store.features(rows, n_antennas, "polar"), store.xy_mm[rows].astype(np.float32)],
                axis=1,
            )
            f.write("\n".join(row_format % tuple(r) for r in table.tolist()) + "\n")
            if progress:
                progress(rows.stop - rows.start)
    tmp.replace(path)


def _n_antennas_from_header(path: Path, columns: list[str]) -> int:
    n_features = len(columns) - len(POSITION_COLUMNS)
    if n_features <= 0 or n_features % (2 * N_SUBCARRIERS):
        raise StoreError(f"{path}: {len(columns)} columns is not a tidy CSI table")
    n_antennas = n_features // (2 * N_SUBCARRIERS)
    if columns != header(n_antennas):
        wrong = next(
            (i, c, e)
            for i, (c, e) in enumerate(zip(columns, header(n_antennas), strict=True))
            if c != e
        )
        raise StoreError(f"{path}: column {wrong[0] + 1} is {wrong[1]!r}, expected {wrong[2]!r}")
    return n_antennas


def iter_tidy_csv(
    path: Path | str, chunk: int = 512
) -> Iterator[tuple[int, np.ndarray, np.ndarray]]:
    """Yield (first line number, polar features float32 [n, F], positions mm [n, 2]) blocks."""
    path = Path(path)
    if not path.is_file():
        raise StoreError(f"no such CSV file: {path}")
    with open(path) as f:
        columns = f.readline().strip().split(",")
        _n_antennas_from_header(path, columns)
        line = 2
        while True:
            try:
                with warnings.catch_warnings():  # the end of the file is not worth a warning
                    warnings.simplefilter("ignore", UserWarning)
                    block = np.loadtxt(f, delimiter=",", dtype=np.float64, ndmin=2, max_rows=chunk)
            except ValueError as exc:
                raise StoreError(f"{path} near line {line}: {exc}") from None
            if block.size == 0:
                return
            if block.shape[1] != len(columns):
                raise StoreError(
                    f"{path} near line {line}: {block.shape[1]} values, header has {len(columns)}"
                )
            bad = ~np.isfinite(block).all(axis=1)
            if bad.any():
                raise StoreError(f"{path} line {line + int(np.argmax(bad))}: NaN or Inf value")
            yield line, block[:, :-2].astype(np.float32), block[:, -2:]
            line += len(block)


def read_tidy_csv(path: Path | str) -> tuple[np.ndarray, np.ndarray]:
    """The whole table in memory: (polar features float32 [N, F], positions mm [N, 2])."""
    blocks = list(iter_tidy_csv(path))
    if not blocks:
        raise StoreError(f"{path}: the table has no rows")
    return (
        np.concatenate([b[1] for b in blocks]),
        np.concatenate([b[2] for b in blocks]),
    )


def import_tidy_csv(
    path: Path | str,
    out: Path | str,
    *,
    array: ArrayName = "ULA",
    overwrite: bool = False,
    progress: Callable[[int], None] | None = None,
) -> CsiStore:
    """Turn a tidy CSV into a store holding the paper's subset of its antenna count."""
    path = Path(path)
    with open(path) as f:
        n_antennas = _n_antennas_from_header(path, f.readline().strip().split(","))
    # Two passes keep memory bounded: the store needs every position before the first row.
    blocks = [p for _, _, p in iter_tidy_csv(path)]
    if not blocks:
        raise StoreError(f"{path}: the table has no rows")
    positions = np.concatenate(blocks)
    writer = StoreWriter(
        out,
        positions,
        array=array,
        antennas=antenna_indices(array, n_antennas),
        source="tidy-csv",
        extra={"source_file": str(path.resolve())},
        overwrite=overwrite,
    )
    for line, features, _ in iter_tidy_csv(path):
        writer.write(line - 2, from_features(features, "polar"))
        if progress:
            progress(len(features))
    return writer.commit()
