"""Stores synthesised from the channel model: a grid of positions (or any set), chunked and
resumable, and, for a store with people in it, a second row with a person in the line of sight
at some of the positions.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from csi.blockage import blockers_of, people_in_the_way
from csi.channel import NOISE_BLOCK, ChannelModel, ChannelParams
from csi.geometry import ArrayName, array_geometry, grid_positions_mm, in_area
from csi.store import CsiStore, StoreWriter


def synthesise_store(
    out: Path | str,
    *,
    pitch_mm: float = 20.0,
    area_mm: tuple[float, float, float, float] | None = None,
    positions_mm: np.ndarray | None = None,
    array: ArrayName = "ULA",
    params: ChannelParams | None = None,
    seed: int = 0,
    chunk: int = 1024,
    overwrite: bool = False,
    progress: Callable[[int], None] | None = None,
    blockage_share: float = 0.0,
) -> CsiStore:
    """Synthesise the CSI of a grid over the four squares into a store (resumable, chunked).

    ``area_mm`` (x min, x max, y min, y max) keeps the grid's positions inside that box: the part
    of the site the robots drive, so a network for it learns no other square. ``positions_mm``
    replaces the grid by any set of positions. Memory is bounded by ``chunk``
    rows, never by the grid; the result depends only on the parameters and ``seed``, not on
    ``chunk``. ``blockage_share``: that share of the positions gets a second row, after all the
    clear ones, with a person standing in its line of sight (:func:`store_blockers`); the clear
    rows are the store made without it.
    """
    params = params or ChannelParams()
    model = ChannelModel(array, params)
    if positions_mm is None:
        positions = grid_positions_mm(pitch_mm)
        if area_mm is not None:
            positions = positions[in_area(positions, area_mm)]
            if not len(positions):
                raise ValueError(f"no grid position lies inside the area {area_mm} mm")
    else:
        positions = positions_mm
    clear_rows = len(positions)
    if blockage_share:
        twins = blocked_twins(clear_rows, blockage_share, seed)
        positions = np.concatenate([positions, positions[twins]])
    chunk = max(NOISE_BLOCK, chunk // NOISE_BLOCK * NOISE_BLOCK)
    writer = StoreWriter(
        out,
        positions,
        array=array,
        antennas=range(64),
        source="synthetic",
        extra={
            "grid": {
                "pitch_mm": pitch_mm if positions_mm is None else None,
                **({"area_mm": list(area_mm)} if area_mm and positions_mm is None else {}),
            },
            "seed": seed,
            "generator": params.to_dict(),
            **(
                {"blockage": {"share": blockage_share, "clear_rows": clear_rows}}
                if blockage_share
                else {}
            ),
        },
        overwrite=overwrite,
    )
    if progress and writer.rows_done:
        progress(writer.rows_done)
    people = _people(positions, clear_rows, model.array, seed)
    for start in range(writer.rows_done, len(positions), chunk):
        rows = positions[start : start + chunk]
        h = model.csi(rows)
        for j in np.flatnonzero(~np.isnan(people[start : start + chunk, 0])):
            h[j] = model.csi(rows[j : j + 1], blockers=blockers_of(people[start + j]))[0]
        for b in range(0, len(rows), NOISE_BLOCK):
            block_rng = np.random.default_rng([seed, (start + b) // NOISE_BLOCK])
            model._measure(h[b : b + NOISE_BLOCK], block_rng)
        writer.write(start, h)
        if progress:
            progress(len(rows))
    if not blockage_share:
        return writer.commit()
    clear = {"clear_rows": clear_rows, "clear_sha256": writer.prefix_sha256(clear_rows)}
    return writer.commit({"blockage": {"share": blockage_share, **clear}})


def blocked_twins(n: int, share: float, seed: int) -> np.ndarray:
    """The (sorted) positions of ``n`` that get a blocked second row, a seeded ``share``."""
    if not 0.0 < share <= 1.0:
        raise ValueError(f"the share of blocked positions must lie in (0, 1], got {share}")
    return np.flatnonzero(np.random.default_rng([seed, 0xB10C, 1]).random(n) < share)


def _people(positions_mm: np.ndarray, clear_rows: int, array: ArrayName, seed: int) -> np.ndarray:
    """[N, 4] NaN for the clear rows, a person (:func:`people_in_the_way`) for the others."""
    antennas_m = array_geometry(array).positions_mm / 1000.0
    out = np.full((len(positions_mm), 4), np.nan)
    out[clear_rows:] = people_in_the_way(positions_mm[clear_rows:] / 1000.0, antennas_m, seed)
    return out


def clear_store_manifest(manifest: dict[str, Any]) -> dict[str, Any] | None:
    """The manifest of the store made without the ``blockage_share`` (the clear rows alone, bit
    for bit), from that of a store with people in it; None for a store without blocked rows."""
    blockage = manifest.get("blockage")
    if not blockage or "clear_sha256" not in blockage:
        return None
    clear = {key: value for key, value in manifest.items() if key != "blockage"}
    return {**clear, "n_positions": blockage["clear_rows"], "sha256": blockage["clear_sha256"]}


def store_blockers(store: CsiStore) -> np.ndarray | None:
    """[N, 4] the person standing in each row's line of sight (NaN rows: nobody) of a store
    :func:`synthesise_store` made with a ``blockage_share``; None for a store without."""
    blockage = store.manifest.get("blockage")
    if not blockage:
        return None
    clear_rows = int(blockage["clear_rows"])
    return _people(store.xy_mm, clear_rows, store.array, int(store.manifest["seed"]))
