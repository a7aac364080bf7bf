"""How well a run did: its error, and how soon it recovered from the kidnapping.

Metrics: mean Euclidean error (the paper's ME), its 90th percentile, and two times after the
kidnapping, each from the jump until the estimate's error falls below a bar and stays there for
:data:`RECOVERY_HOLD` consecutive frames: the **recovery** time, back to its own accuracy
(``max(100 mm, 2 x its median error before the jump)``), and the **re-localisation** time, back
to the accuracy of the CSI it runs on (``max(100 mm, 2 x the raw fixes' median error before the
jump)``, one bar for every filter of a run). A filter that tracked within 10 mm before the jump
has only the new place's fixes after it, as a worse one has: the first time asks whether it is
as good as before, the second whether it found the robot.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np

from simulator_client.grid_options import BLOCKAGES
from simulator_client.records import RunKey, RunRecord

RECOVERY_HOLD = 3
RECOVERY_FLOOR_MM = 100.0
#: How the report names each Kalman option.
KALMAN_LABEL = {
    "off": "off (raw)",
    "paper": "paper",
    "tuned": "tuned",
    "tuned+odometry": "tuned + odometry",
    "mcl": "mcl",
    "mcl+odometry": "mcl + odometry",
    "adaptive": "adaptive",
}


def recovery_time_s(
    record: RunRecord, which: str = "estimate", bar_from: str | None = None
) -> float | None:
    """Seconds from the kidnapping until ``which``'s error is back below ``max(100 mm, 2 x``
    the pre-kidnap median error of ``bar_from`` (default: ``which`` itself)) for
    :data:`RECOVERY_HOLD` frames (None: never)."""
    if record.kidnap_t_s is None:
        return None
    err = record.errors_mm(which)
    before = record.t_s < record.kidnap_t_s
    after = np.flatnonzero(~before)
    if not before.any() or len(after) == 0:
        return None
    reference = err if bar_from is None else record.errors_mm(bar_from)
    threshold = max(RECOVERY_FLOOR_MM, 2.0 * float(np.median(reference[before])))
    ok = err[after] < threshold
    for i in range(len(after) - RECOVERY_HOLD + 1):
        if ok[i : i + RECOVERY_HOLD].all():
            return float(record.t_s[after[i]] - record.kidnap_t_s)
    return None


def relocalisation_time_s(record: RunRecord) -> float | None:
    """Seconds from the kidnapping until the estimate is back within the CSI's accuracy: the
    bar of :func:`recovery_time_s` from the raw fixes' error, the same for every filter."""
    return recovery_time_s(record, bar_from="raw")


def recovered_within(seconds: float | None, limit_s: float) -> bool:
    """A recovery or re-localisation time (None: never) at most ``limit_s``."""
    return seconds is not None and seconds <= limit_s


@dataclass(frozen=True)
class Summary:
    mean_mm: float
    p90_mm: float
    recovery_s: float | None
    relocalisation_s: float | None
    frames: int


def summarise(record: RunRecord) -> Summary:
    err = record.errors_mm()
    return Summary(
        mean_mm=float(err.mean()),
        p90_mm=float(np.percentile(err, 90)),
        recovery_s=recovery_time_s(record),
        relocalisation_s=relocalisation_time_s(record),
        frames=len(err),
    )


def by_key(records: Sequence[RunRecord]) -> dict[RunKey, RunRecord]:
    """The runs of a grid by their cell."""
    return {r.key: r for r in records}


def grid_axes(records: Sequence[RunRecord]) -> tuple[list[str], list[str], list[int], list[str]]:
    """The grid's cases, noise levels, antenna counts and Kalman options, in reading order."""
    order = {"none": 0, "low": 1, "medium": 2, "high": 3}
    order.update({"off": 0, "paper": 1, "tuned": 2, "tuned+odometry": 3, "mcl": 4})
    order.update({"mcl+odometry": 5, "adaptive": 6})
    keys = [r.key for r in records]
    cases = sorted({k.case for k in keys})
    noises = sorted({k.noise for k in keys}, key=lambda n: order.get(n, 9))
    antennas = sorted({k.n_antennas for k in keys})
    kalman = sorted({k.kalman for k in keys}, key=lambda n: order.get(n, 9))
    return cases, noises, antennas, kalman


def blockages(records: Sequence[RunRecord]) -> list[str]:
    """The grid's blockage options, in :data:`~simulator_client.blockage.BLOCKAGES`' order."""
    return [b for b in BLOCKAGES if any(r.key.blockage == b for r in records)]


def tuned_vs_raw(
    records: Sequence[RunRecord], option: str = "tuned", fraction: float = 1.0
) -> tuple[int, int, list[str]]:
    """Cells where ``option``'s mean error is at or below ``fraction`` x the raw one:
    (ok, total, misses)."""
    idx = by_key(records)
    ok, total, misses = 0, 0, []
    for key, rec in idx.items():
        if key.kalman != option:
            continue
        raw = idx.get(replace(key, kalman="off"))
        raw_mm = summarise(raw).mean_mm if raw else float(rec.errors_mm("raw").mean())
        tuned_mm = summarise(rec).mean_mm
        total += 1
        if tuned_mm <= fraction * raw_mm:
            ok += 1
        else:
            blocked = "" if key.blockage == "none" else f" {key.blockage} blocking"
            misses.append(
                f"{key.case}{blocked} {key.noise} {key.n_antennas} antennas: "
                f"{KALMAN_LABEL.get(option, option)} {tuned_mm:.1f} mm vs raw {raw_mm:.1f} mm"
            )
    return ok, total, misses
