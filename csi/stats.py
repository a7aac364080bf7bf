"""Realism statistics of CSI frames, for comparing a synthetic store with the real dataset.

The reference figures were measured on real files of the KU Leuven ULA scenario (and on the
paper authors' published route data); they are facts, transcribed here so that `hynn data stats`
and the tests can compare without the real files.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from csi.geometry import SQUARES_MM, antenna_indices
from csi.store import CsiStore

#: Offsets (mm, along +y) at which spatial correlation is reported.
CORRELATION_OFFSETS_MM: tuple[int, ...] = (5, 10, 20, 50)

#: Figures of the real ULA data: (all 64 antennas, 8 central antennas).
REAL_ULA_REFERENCE: dict[str, tuple[float, float]] = {
    "modulus mean": (0.501, 0.295),
    "modulus std": (0.407, 0.137),
    "modulus p5": (0.075, 0.078),
    "modulus p95": (1.29, 0.53),
    "subcarrier spread (std/mean)": (0.198, 0.286),
    "corr 5 mm": (0.993, 0.985),
    "corr 10 mm": (0.976, 0.948),
    "corr 20 mm": (0.920, 0.820),
    "corr 50 mm": (0.846, 0.652),
}
REAL_ULA_STRONGEST_WEAKEST_DB = 27.9
REAL_ULA_BAND_EDGE_RATIO = 0.82

#: Subcarriers averaged for the band-edge ratio: the 5 outermost on each side vs the middle 20.
_EDGE = np.r_[0:5, 95:100]
_MID = np.arange(40, 60)


@dataclass(frozen=True)
class RealismStats:
    """Statistics of a set of frames for the 64 antennas and the 8 central ones."""

    values: dict[str, tuple[float, float]]
    strongest_weakest_db: float
    band_edge_ratio: float
    n_frames: int


def modulus_stats(frames: np.ndarray) -> dict[str, float]:
    """Modulus mean/std/p5/p95 and the spread across subcarriers of complex frames [N, A, 100]."""
    m = np.abs(np.asarray(frames))
    per_cell = m.std(axis=-1) / np.maximum(m.mean(axis=-1), 1e-12)
    return {
        "modulus mean": float(m.mean()),
        "modulus std": float(m.std()),
        "modulus p5": float(np.percentile(m, 5)),
        "modulus p95": float(np.percentile(m, 95)),
        "subcarrier spread (std/mean)": float(per_cell.mean()),
    }


def strongest_weakest_db(frames: np.ndarray) -> float:
    """Median over frames of the strongest-to-weakest antenna ratio of mean modulus, in dB."""
    per_antenna = np.abs(np.asarray(frames)).mean(axis=-1)  # [N, A]
    ratio = per_antenna.max(axis=1) / np.maximum(per_antenna.min(axis=1), 1e-12)
    return float(np.median(20 * np.log10(ratio)))


def band_edge_ratio(frames: np.ndarray) -> float:
    """Mean modulus of the outermost subcarriers over that of mid-band."""
    m = np.abs(np.asarray(frames))
    return float(m[..., _EDGE].mean() / m[..., _MID].mean())


def correlation(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """|<a, b>| / (|a| |b|) of paired frames [N, A, 100] (each frame flattened)."""
    a2 = np.asarray(a).reshape(len(a), -1)
    b2 = np.asarray(b).reshape(len(b), -1)
    inner = np.abs(np.sum(np.conj(a2) * b2, axis=1))
    return inner / np.maximum(np.linalg.norm(a2, axis=1) * np.linalg.norm(b2, axis=1), 1e-30)


def track_starts_mm(n: int, rng: np.random.Generator, max_offset_mm: float) -> np.ndarray:
    """Random (x, y) starts inside the squares, leaving room for a track along +y."""
    square = rng.integers(0, len(SQUARES_MM), n)
    starts = np.empty((n, 2))
    for i, s in enumerate(square):
        (x0, x1), (y0, y1) = SQUARES_MM[s]
        starts[i] = rng.uniform(x0, x1), rng.uniform(y0, y1 - max_offset_mm)
    return starts


def realism_stats(
    frames: np.ndarray,
    pairs: dict[int, tuple[np.ndarray, np.ndarray]] | None = None,
    array: str = "ULA",
) -> RealismStats:
    """All statistics of frames [N, 64, 100]; ``pairs`` maps an offset (mm) to frame pairs."""
    central = list(antenna_indices(array, 8))  # type: ignore[arg-type]
    all_stats = modulus_stats(frames)
    c8_stats = modulus_stats(frames[:, central])
    values = {k: (all_stats[k], c8_stats[k]) for k in all_stats}
    for offset, (a, b) in (pairs or {}).items():
        if len(a):
            values[f"corr {offset} mm"] = (
                float(correlation(a, b).mean()),
                float(correlation(a[:, central], b[:, central]).mean()),
            )
    return RealismStats(
        values=values,
        strongest_weakest_db=strongest_weakest_db(frames),
        band_edge_ratio=band_edge_ratio(frames),
        n_frames=len(frames),
    )


def grid_pairs(
    positions_mm: np.ndarray, offsets_mm: Sequence[int], limit: int = 2000, seed: int = 0
) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    """Row index pairs (i, j) of a grid with position j = position i + (0, offset).

    Offsets that are not multiples of the grid pitch have no pairs (an empty entry).
    """
    keys = {(round(x, 3), round(y, 3)): i for i, (x, y) in enumerate(positions_mm[:, :2])}
    rng = np.random.default_rng(seed)
    out: dict[int, tuple[np.ndarray, np.ndarray]] = {}
    for offset in offsets_mm:
        i_rows, j_rows = [], []
        for (x, y), i in keys.items():
            j = keys.get((x, round(y + offset, 3)))
            if j is not None:
                i_rows.append(i)
                j_rows.append(j)
        idx = np.arange(len(i_rows))
        if len(idx) > limit:
            idx = np.sort(rng.choice(len(idx), limit, replace=False))
        out[offset] = (np.asarray(i_rows, dtype=int)[idx], np.asarray(j_rows, dtype=int)[idx])
    return out


def format_table(
    rows: dict[str, tuple[float, float]],
    reference: dict[str, tuple[float, float]],
    extra: list[tuple[str, float, float]],
    title: str,
) -> str:
    """A Markdown table: statistic | measured (64 / 8 central) | real reference (64 / 8 central)."""
    lines = [
        f"### {title}",
        "",
        "| statistic | measured: 64 | real: 64 | measured: 8 central | real: 8 central |",
        "|---|---|---|---|---|",
    ]
    for name, ref in reference.items():
        ours = rows.get(name)
        o64, o8 = (f"{ours[0]:.3f}", f"{ours[1]:.3f}") if ours else ("n/a", "n/a")
        lines.append(f"| {name} | {o64} | {ref[0]:.3f} | {o8} | {ref[1]:.3f} |")
    for name, ours_value, ref_value in extra:
        lines.append(f"| {name} | {ours_value:.3f} | {ref_value:.3f} | | |")
    return "\n".join(lines)


#: The dataset's first track, where the real reference figures were measured: x = -1437 mm,
#: y from 1155 mm to 2405 mm (the first column of the first square).
REFERENCE_TRACK_X_MM = -1437.0
REFERENCE_TRACK_Y_MM = (1155.0, 2405.0)


def reference_track_mm(step_mm: float = 5.0) -> np.ndarray:
    y0, y1 = REFERENCE_TRACK_Y_MM
    ys = np.arange(y0, y1 + 1e-9, step_mm)
    return np.stack([np.full(len(ys), REFERENCE_TRACK_X_MM), ys], axis=1)


def _track_rows(positions_mm: np.ndarray) -> np.ndarray:
    x, y = positions_mm[:, 0], positions_mm[:, 1]
    y0, y1 = REFERENCE_TRACK_Y_MM
    return np.flatnonzero((np.abs(x - REFERENCE_TRACK_X_MM) < 0.5) & (y >= y0) & (y <= y1))


def _render(stats: RealismStats, title: str, notes: list[str]) -> str:
    extra = [
        (
            "strongest/weakest antenna (dB)",
            stats.strongest_weakest_db,
            REAL_ULA_STRONGEST_WEAKEST_DB,
        ),
        ("band edge / mid-band", stats.band_edge_ratio, REAL_ULA_BAND_EDGE_RATIO),
    ]
    table = format_table(stats.values, REAL_ULA_REFERENCE, extra, title)
    return table + "\n\n" + "\n".join(f"- {n}" for n in notes)


def store_report(store: CsiStore) -> str:
    """The realism table of a store (a :class:`csi.store.CsiStore`) as Markdown.

    Statistics are taken on the reference track; a spatial offset the store's grid cannot
    provide is measured on the store's own generator (synthetic stores) or left out.
    """
    from csi.channel import ChannelModel, ChannelParams

    if len(store.antenna_indices) != 64:
        raise ValueError("realism statistics need a store with all 64 antennas")
    rows = _track_rows(store.positions_mm)
    notes = [f"store {store.path} ({store.manifest.get('source')}, {len(store)} positions)"]
    if len(rows) < 10:
        rows = np.arange(len(store))
        notes.append("the store does not cover the reference track: statistics over all rows")
    else:
        notes.append(f"{len(rows)} positions on the reference track x = -1437 mm")
    frames = np.asarray(store.csi[rows])
    positions = store.positions_mm[rows]
    pairs = grid_pairs(positions, CORRELATION_OFFSETS_MM)
    pair_frames = {o: (frames[i], frames[j]) for o, (i, j) in pairs.items() if len(i)}
    missing = [o for o in CORRELATION_OFFSETS_MM if o not in pair_frames]
    generator = store.manifest.get("generator")
    if missing and generator is not None:
        model = ChannelModel(store.array, ChannelParams.from_dict(generator))
        rng = np.random.default_rng(store.manifest.get("seed", 0))
        track = model.csi(reference_track_mm(5.0), rng)
        for o in missing:
            pair_frames[o] = (track[: -o // 5], track[o // 5 :])
        notes.append(
            f"correlation at {', '.join(map(str, missing))} mm: finer than the grid, measured "
            "on the store's generator along the track at 5 mm steps"
        )
    elif missing:
        notes.append(f"correlation at {', '.join(map(str, missing))} mm: not on this grid")
    stats = realism_stats(frames, pair_frames, store.array)
    return _render(stats, "Realism: this store vs the real ULA data", notes)


def real_samples_report(scenario_dir: Path | str) -> str:
    """The same table for real sample files (consecutive samples taken as 5 mm apart)."""
    from csi.kuleuven import SAMPLES_DIR, load_sample

    files = sorted((Path(scenario_dir) / SAMPLES_DIR).glob("channel_measurement_*.npy"))
    if not files:
        raise ValueError(f"no samples/channel_measurement_*.npy under {scenario_dir}")
    frames = np.stack([load_sample(f) for f in files[:2000]])
    pairs = {
        o: (frames[: -o // 5], frames[o // 5 :])
        for o in CORRELATION_OFFSETS_MM
        if len(frames) > o // 5
    }
    stats = realism_stats(frames, pairs, "ULA")
    notes = [
        f"{len(frames)} real samples from {scenario_dir}; consecutive samples taken as 5 mm apart"
    ]
    return _render(stats, "Realism: real sample files vs the reference figures", notes)
