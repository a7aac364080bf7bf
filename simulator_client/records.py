"""What one run recorded, frame by frame, and its tidy CSV (so a report can be redrawn offline).

Every frame is recorded: truth, raw and filtered estimates, the gate's verdict, server and
round-trip latency; a run of the experiment also keeps what a recording needs beyond the CSV.
"""

from __future__ import annotations

import csv
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from simulator_client.route import OdometryTrack

#: A Kalman option run with the robot's wheel odometry: ``tuned`` + this.
WITH_ODOMETRY = "+odometry"


@dataclass(frozen=True)
class RunKey:
    case: str
    noise: str
    n_antennas: int
    kalman: str
    blockage: str = "none"  # simulator_client.blockage.BLOCKAGES


@dataclass
class RunRecord:
    """Every frame of one run (one session)."""

    key: RunKey
    t_s: np.ndarray  # [F]
    true_xy_m: np.ndarray  # [F, 2]
    raw_xy_m: np.ndarray  # [F, 2]
    filtered_xy_m: np.ndarray  # [F, 2], NaN without a filter
    accepted: np.ndarray  # [F] int8: 1 accepted, 0 rejected, -1 no filter
    reinitialised: np.ndarray  # [F] bool
    server_latency_ms: np.ndarray  # [F]
    round_trip_ms: np.ndarray  # [F]
    kidnap_t_s: float | None = None
    # What a recording needs beyond the CSV (simulator_client.recording); None when not known.
    raw_std_m: np.ndarray | None = None  # [F, 2], the bundle's 1-sigma per axis, NaN if none
    raw_corr: np.ndarray | None = None  # [F], the correlation of its x and y errors, NaN if none
    covariance_m2: np.ndarray | None = None  # [F, 2, 2], the filter's, NaN without one
    heading_rad: np.ndarray | None = None  # [F], the filter's, NaN before it has odometry
    wheel_scale: np.ndarray | None = None  # [F], the filter's estimate, NaN without odometry
    misfit: np.ndarray | None = None  # [F] int8: 1 the fixes misfit, 0 they fit, -1 no verdict
    true_yaw_rad: np.ndarray | None = None  # [F]
    twists: OdometryTrack | None = None  # the wheel odometry the robot posted, one per step
    blocked: np.ndarray | None = None  # [F] bool, the blockage blocked the frame; None: no blockage

    @property
    def filtered(self) -> bool:
        return self.key.kalman != "off"

    @property
    def odometry(self) -> bool:
        return self.key.kalman.endswith(WITH_ODOMETRY)

    def estimate_xy_m(self, which: str = "estimate") -> np.ndarray:
        """``raw``, ``filtered``, or ``estimate`` (the run's output: filtered when it has one)."""
        if which == "raw" or (which == "estimate" and not self.filtered):
            return self.raw_xy_m
        return self.filtered_xy_m

    def errors_mm(self, which: str = "estimate") -> np.ndarray:
        return 1000.0 * np.linalg.norm(self.estimate_xy_m(which) - self.true_xy_m, axis=1)


CSV_COLUMNS = (
    "case",
    "noise",
    "antennas",
    "kalman",
    "t_s",
    "true_x_m",
    "true_y_m",
    "raw_x_m",
    "raw_y_m",
    "filtered_x_m",
    "filtered_y_m",
    "accepted",
    "reinitialised",
    "server_latency_ms",
    "round_trip_ms",
    "kidnap_t_s",
    "blockage",
    "blocked",
)
#: Columns a frames CSV may lack (written before there were blockage events): their defaults.
_OPTIONAL = {"blockage": "none", "blocked": ""}


def write_frames_csv(records: Iterable[RunRecord], path: Path) -> None:
    """One row per frame, every run, in the order they ran."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(CSV_COLUMNS)
        for r in records:
            k = r.key
            kidnap = "" if r.kidnap_t_s is None else repr(r.kidnap_t_s)
            for i in range(len(r.t_s)):
                w.writerow(
                    [
                        k.case,
                        k.noise,
                        k.n_antennas,
                        k.kalman,
                        repr(float(r.t_s[i])),
                        *(repr(float(v)) for v in r.true_xy_m[i]),
                        *(repr(float(v)) for v in r.raw_xy_m[i]),
                        *("" if np.isnan(v) else repr(float(v)) for v in r.filtered_xy_m[i]),
                        "" if r.accepted[i] < 0 else int(r.accepted[i]),
                        int(r.reinitialised[i]),
                        f"{r.server_latency_ms[i]:.4f}",
                        f"{r.round_trip_ms[i]:.4f}",
                        kidnap,
                        k.blockage,
                        "" if r.blocked is None else int(r.blocked[i]),
                    ]
                )


def read_frames_csv(path: Path) -> list[RunRecord]:
    """The records of :func:`write_frames_csv` back, run by run."""
    groups: dict[RunKey, list[dict[str, str]]] = {}
    with open(path, newline="") as f:
        reader = csv.DictReader(f)
        missing = set(CSV_COLUMNS) - set(reader.fieldnames or ()) - set(_OPTIONAL)
        if missing:
            raise ValueError(f"{path} is not a frames CSV of hynn simulate: no {sorted(missing)}")
        for row in reader:
            row = {**_OPTIONAL, **row}
            key = RunKey(
                row["case"], row["noise"], int(row["antennas"]), row["kalman"], row["blockage"]
            )
            groups.setdefault(key, []).append(row)

    def col(rows: list[dict[str, str]], name: str) -> np.ndarray:
        return np.array([float(r[name]) if r[name] != "" else np.nan for r in rows])

    records = []
    for key, rows in groups.items():
        acc = col(rows, "accepted")
        kidnap = rows[0]["kidnap_t_s"]
        blocked = col(rows, "blocked")
        records.append(
            RunRecord(
                key=key,
                t_s=col(rows, "t_s"),
                true_xy_m=np.stack([col(rows, "true_x_m"), col(rows, "true_y_m")], 1),
                raw_xy_m=np.stack([col(rows, "raw_x_m"), col(rows, "raw_y_m")], 1),
                filtered_xy_m=np.stack([col(rows, "filtered_x_m"), col(rows, "filtered_y_m")], 1),
                accepted=np.where(np.isnan(acc), -1, acc).astype(np.int8),
                reinitialised=col(rows, "reinitialised").astype(bool),
                server_latency_ms=col(rows, "server_latency_ms"),
                round_trip_ms=col(rows, "round_trip_ms"),
                kidnap_t_s=float(kidnap) if kidnap else None,
                blocked=None if np.isnan(blocked).any() else blocked.astype(bool),
            )
        )
    return records
