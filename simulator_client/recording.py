"""Runs as MCAP recordings of ROS 2 messages, for Foxglove, ``ros2 bag`` or rosbags.

Each run is a robot on topics named as a ROS 2 robot's would be (``/epuck2/...``; with several
runs in one file, each under its own namespace ``/<case>_<noise>_a<antennas>_<kalman>/epuck2/``):

- ``ground_truth``: the simulator's pose, ``geometry_msgs/msg/PoseWithCovarianceStamped`` in
  ``map``, covariance zero;
- ``csi_fix``: the model's raw fix, covariance from the answer's ``raw_std`` and ``raw_corr``
  (a bundle without its own uncertainty: its validation covariance, as the service's filter
  uses it);
- ``pose``: the filtered pose (runs with a filter), covariance the answer's 2x2; the heading
  as orientation once the session has odometry;
- ``odom``: the wheel odometry the robot sent (runs with odometry), ``nav_msgs/msg/Odometry``
  in ``odom`` for ``base_link``: the twist and its variances, and the pose dead-reckoned from
  the twists since the start (its covariance is not estimated: zero); ``/tf_static`` places
  ``odom`` in ``map`` at the true start pose (with several runs: ``<run>/odom``, one transform
  a run), so that a viewer shows the odometry beside the other tracks.

Stamps are the simulated time (the frames' timestamps); positions are metres. Only the x, y
(and yaw) entries of a 6x6 covariance are known; the rest are zero.
"""

from __future__ import annotations

import math
import re
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from csi.bundle import stated_covariance
from simulator_client.records import RunRecord
from simulator_client.route import OdometryTrack

ROBOT = "epuck2"
POSE = "geometry_msgs/msg/PoseWithCovarianceStamped"
ODOMETRY = "nav_msgs/msg/Odometry"
TF = "tf2_msgs/msg/TFMessage"

# The message definitions as ROS 2 (Humble) ships them, dependencies after a separator line:
# the schema every MCAP reader decodes the CDR bytes with.
_SEP = "=" * 80 + "\n"
_HEADER = (
    f"{_SEP}MSG: std_msgs/Header\nbuiltin_interfaces/Time stamp\nstring frame_id\n"
    f"{_SEP}MSG: builtin_interfaces/Time\nint32 sec\nuint32 nanosec\n"
)
_POSE = (
    f"{_SEP}MSG: geometry_msgs/PoseWithCovariance\nPose pose\nfloat64[36] covariance\n"
    f"{_SEP}MSG: geometry_msgs/Pose\nPoint position\nQuaternion orientation\n"
    f"{_SEP}MSG: geometry_msgs/Point\nfloat64 x\nfloat64 y\nfloat64 z\n"
    f"{_SEP}MSG: geometry_msgs/Quaternion\nfloat64 x\nfloat64 y\nfloat64 z\nfloat64 w\n"
)
_VECTOR3 = f"{_SEP}MSG: geometry_msgs/Vector3\nfloat64 x\nfloat64 y\nfloat64 z\n"
MSGDEFS = {
    POSE: "std_msgs/Header header\ngeometry_msgs/PoseWithCovariance pose\n" + _HEADER + _POSE,
    ODOMETRY: (
        "std_msgs/Header header\nstring child_frame_id\n"
        "geometry_msgs/PoseWithCovariance pose\ngeometry_msgs/TwistWithCovariance twist\n"
        + _HEADER
        + _POSE
        + f"{_SEP}MSG: geometry_msgs/TwistWithCovariance\nTwist twist\nfloat64[36] covariance\n"
        + f"{_SEP}MSG: geometry_msgs/Twist\nVector3 linear\nVector3 angular\n"
        + _VECTOR3
    ),
    TF: (
        "geometry_msgs/TransformStamped[] transforms\n"
        f"{_SEP}MSG: geometry_msgs/TransformStamped\n"
        "std_msgs/Header header\nstring child_frame_id\nTransform transform\n"
        + _HEADER
        + f"{_SEP}MSG: geometry_msgs/Transform\nVector3 translation\nQuaternion rotation\n"
        + _VECTOR3
        + f"{_SEP}MSG: geometry_msgs/Quaternion\nfloat64 x\nfloat64 y\nfloat64 z\nfloat64 w\n"
    ),
}


def stamp(t_s: float) -> dict[str, int]:
    """builtin_interfaces/Time of a simulated time, s."""
    ns = round(t_s * 1e9)
    return {"sec": ns // 1_000_000_000, "nanosec": ns % 1_000_000_000}


def covariance6(xy: np.ndarray | None = None, yaw_var: float = 0.0) -> list[float]:
    """The row-major 6x6 (x, y, z, roll, pitch, yaw) with the known 2x2 block and yaw."""
    out = np.zeros((6, 6))
    if xy is not None:
        out[:2, :2] = xy
    out[5, 5] = yaw_var
    return [float(v) for v in out.reshape(-1)]


def _quaternion(yaw: float | None) -> dict[str, float]:
    half = 0.0 if yaw is None or math.isnan(yaw) else yaw / 2.0
    return {"x": 0.0, "y": 0.0, "z": math.sin(half), "w": math.cos(half)}


def _pose(x: float, y: float, yaw: float | None, cov: list[float]) -> dict[str, Any]:
    return {
        "pose": {
            "position": {"x": float(x), "y": float(y), "z": 0.0},
            "orientation": _quaternion(yaw),
        },
        "covariance": cov,
    }


def _stamped(
    t_s: float, frame_id: str, x: float, y: float, yaw: float | None, cov: list[float]
) -> dict[str, Any]:
    return {"header": {"stamp": stamp(t_s), "frame_id": frame_id}, "pose": _pose(x, y, yaw, cov)}


def run_name(record: RunRecord) -> str:
    """``tc3_none_a8_tuned_odometry`` (``tc1_person_none_a8_tuned`` when blocked): the run as
    a ROS name token."""
    k = record.key
    blocked = "" if k.blockage == "none" else f"{k.blockage}_"
    name = f"{k.case}_{blocked}{k.noise}_a{k.n_antennas}_{k.kalman}"
    run = re.sub(r"[^a-z0-9]+", "_", name.lower())
    return run.strip("_")


def namespace(record: RunRecord, several: bool) -> str:
    """``/epuck2``, or ``/<run>/epuck2`` when the file holds several runs."""
    return f"/{run_name(record)}/{ROBOT}" if several else f"/{ROBOT}"


def pose_messages(
    record: RunRecord, fix_cov_m2: np.ndarray | None = None
) -> dict[str, list[tuple[float, dict[str, Any]]]]:
    """(stamp, message) per topic suffix (``ground_truth``, ``csi_fix``, ``pose``) of one run.

    ``fix_cov_m2``: the raw fix's covariance where the answer has no ``raw_std``."""
    n = len(record.t_s)
    yaw = record.true_yaw_rad if record.true_yaw_rad is not None else np.full(n, np.nan)
    std = record.raw_std_m if record.raw_std_m is not None else np.full((n, 2), np.nan)
    corr = record.raw_corr if record.raw_corr is not None else np.full(n, np.nan)
    cov = record.covariance_m2 if record.covariance_m2 is not None else np.full((n, 2, 2), np.nan)
    heading = record.heading_rad if record.heading_rad is not None else np.full(n, np.nan)
    out: dict[str, list[tuple[float, dict[str, Any]]]] = {"ground_truth": [], "csi_fix": []}
    if record.filtered:
        out["pose"] = []
    for i, t in enumerate(map(float, record.t_s)):
        x, y = record.true_xy_m[i]
        out["ground_truth"].append((t, _stamped(t, "map", x, y, yaw[i], covariance6())))
        fix = stated_covariance(std[i], corr[i]) if np.isfinite(std[i]).all() else fix_cov_m2
        x, y = record.raw_xy_m[i]
        out["csi_fix"].append((t, _stamped(t, "map", x, y, None, covariance6(fix))))
        if record.filtered and np.isfinite(record.filtered_xy_m[i]).all():
            x, y = record.filtered_xy_m[i]
            c = covariance6(cov[i] if np.isfinite(cov[i]).all() else None)
            out["pose"].append((t, _stamped(t, "map", x, y, heading[i], c)))
    return out


def odometry_messages(track: OdometryTrack, prefix: str = "") -> list[tuple[float, dict[str, Any]]]:
    """nav_msgs/Odometry per step: the twist sent, the pose dead-reckoned from the twists, in
    ``<prefix>odom`` for ``<prefix>base_link``."""
    x = y = yaw = 0.0
    out = []
    for k, t in enumerate(map(float, track.t_s)):
        v, omega = float(track.v_m_s[k]), float(track.omega_rad_s[k])
        if k:  # row k is the twist over the step before it
            dt = t - float(track.t_s[k - 1])
            x += v * dt * math.cos(yaw + omega * dt / 2.0)
            y += v * dt * math.sin(yaw + omega * dt / 2.0)
            yaw += omega * dt
        twist_cov = np.zeros((6, 6))
        twist_cov[0, 0], twist_cov[5, 5] = track.v_var[k], track.omega_var[k]
        message = {
            "header": {"stamp": stamp(t), "frame_id": f"{prefix}odom"},
            "child_frame_id": f"{prefix}base_link",
            "pose": _pose(x, y, yaw, covariance6()),
            "twist": {
                "twist": {
                    "linear": {"x": v, "y": 0.0, "z": 0.0},
                    "angular": {"x": 0.0, "y": 0.0, "z": omega},
                },
                "covariance": [float(c) for c in twist_cov.reshape(-1)],
            },
        }
        out.append((t, message))
    return out


def odom_in_map(record: RunRecord, prefix: str = "") -> dict[str, Any] | None:
    """geometry_msgs/TransformStamped ``map`` -> ``<prefix>odom``: the true pose where the
    odometry starts (the first frame's, at t = 0), or None when it is not known."""
    if record.twists is None or record.true_yaw_rad is None or float(record.t_s[0]) != 0.0:
        return None
    x, y = map(float, record.true_xy_m[0])
    return {
        "header": {"stamp": stamp(0.0), "frame_id": "map"},
        "child_frame_id": f"{prefix}odom",
        "transform": {
            "translation": {"x": x, "y": y, "z": 0.0},
            "rotation": _quaternion(float(record.true_yaw_rad[0])),
        },
    }


def write_mcap(
    records: Iterable[RunRecord],
    path: Path,
    fix_cov_m2: Mapping[int, np.ndarray] | None = None,
) -> dict[str, int]:
    """Write the runs to ``path``; returns the message count per topic.

    ``fix_cov_m2``: per antenna count, the raw fix's covariance (m^2) for answers without
    ``raw_std`` (the model's validation covariance)."""
    from mcap_ros2.writer import Writer

    runs = list(records)
    counts: dict[str, int] = {}
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "wb") as f:
        writer = Writer(f)
        schemas = {name: writer.register_msgdef(name, text) for name, text in MSGDEFS.items()}

        def write(topic: str, schema: str, messages: list[tuple[float, dict[str, Any]]]) -> None:
            for t, message in messages:
                ns = round(t * 1e9)
                writer.write_message(
                    topic=topic,
                    schema=schemas[schema],
                    message=message,
                    log_time=ns,
                    publish_time=ns,
                    sequence=counts.get(topic, 0),
                )
                counts[topic] = counts.get(topic, 0) + 1

        several = len(runs) > 1
        transforms = []
        for record in runs:
            ns = namespace(record, several)
            fallback = (fix_cov_m2 or {}).get(record.key.n_antennas)
            for suffix, messages in pose_messages(record, fallback).items():
                write(f"{ns}/{suffix}", POSE, messages)
            if record.twists is not None:
                prefix = f"{run_name(record)}/" if several else ""
                write(f"{ns}/odom", ODOMETRY, odometry_messages(record.twists, prefix))
                transform = odom_in_map(record, prefix)
                if transform is not None:
                    transforms.append(transform)
        if transforms:
            write("/tf_static", TF, [(0.0, {"transforms": transforms})])
        writer.finish()
    return counts
