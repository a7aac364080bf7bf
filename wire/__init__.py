"""The wire protocol that the service and its clients share: header names, content types, the
odometry's fields and query names, and the ``/stream`` message header.

Standard library only: the service (:mod:`service`) and every client (:mod:`simulator_client`,
:mod:`loadtest`) import it, and none of them imports another. The frame's features themselves
(``A * 200`` little-endian float32 values per frame, antenna by antenna and within an antenna
subcarrier by subcarrier, each subcarrier's pair side by side) are :mod:`csi.features`'s layout.
"""

from __future__ import annotations

import struct

#: The header that carries a client's API key.
API_KEY_HEADER = "X-API-Key"
#: The header that makes ``POST /sessions`` safe to retry.
IDEMPOTENCY_KEY_HEADER = "Idempotency-Key"

JSON = "application/json"
#: msgpack bodies: the registered type first, then the older name clients still send.
MSGPACK = ("application/msgpack", "application/x-msgpack")
#: Raw bodies: little-endian float32 features.
OCTET = "application/octet-stream"

#: A session's filter modes (``kalman.mode`` of ``POST /sessions``): the paper's filter, the
#: tuned EKF, Monte Carlo localisation, the EKF that adapts its noise to the session's fixes;
#: ``off`` (no filter) is ``kalman.enabled`` false.
FILTER_MODES = ("paper", "tuned", "mcl", "adaptive")

#: A frame's wheel odometry (a twist and its variances: m/s, rad/s, (m/s)^2, (rad/s)^2), in
#: JSON bodies by these names.
ODOMETRY_FIELDS = ("v", "omega", "v_var", "omega_var")
#: The same fields as query parameters of a binary frame: ``odom_v``, ``odom_omega``, ...
ODOMETRY_QUERY_PREFIX = "odom_"
ODOMETRY_QUERY = tuple(ODOMETRY_QUERY_PREFIX + name for name in ODOMETRY_FIELDS)

#: A ``/stream`` message's header, little-endian: magic, version (uint8), flags (uint8),
#: reserved (uint16, 0), the frame's timestamp (float64, s), then the odometry's four fields
#: (float32; read only when :data:`STREAM_FLAG_ODOMETRY` is set). The features follow.
STREAM_HEADER = struct.Struct("<4sBBHd4f")
STREAM_MAGIC = b"HYNS"
STREAM_VERSION = 1
STREAM_FLAG_ODOMETRY = 1

Twist = tuple[float, float, float, float]


class StreamHeaderError(ValueError):
    """A ``/stream`` message whose header is not one this version reads."""


def pack_stream_header(timestamp: float, odometry: Twist | None = None) -> bytes:
    """The header of a ``/stream`` message for a frame at ``timestamp`` (s), with its
    odometry (:data:`ODOMETRY_FIELDS`, in order) or without."""
    if odometry is None:
        return STREAM_HEADER.pack(STREAM_MAGIC, STREAM_VERSION, 0, 0, timestamp, 0.0, 0.0, 0.0, 0.0)
    flags = STREAM_FLAG_ODOMETRY
    return STREAM_HEADER.pack(STREAM_MAGIC, STREAM_VERSION, flags, 0, timestamp, *odometry)


def unpack_stream_header(message: bytes) -> tuple[float, Twist | None]:
    """A ``/stream`` message's timestamp and odometry (None without); the features start at
    ``STREAM_HEADER.size``. Raises :class:`StreamHeaderError` saying what is wrong."""
    if len(message) < STREAM_HEADER.size:
        raise StreamHeaderError(
            f"a /stream message starts with a {STREAM_HEADER.size}-byte header; "
            f"got {len(message)} bytes"
        )
    magic, version, flags, _, timestamp, *twist = STREAM_HEADER.unpack_from(message)
    if magic != STREAM_MAGIC or version != STREAM_VERSION:
        raise StreamHeaderError(
            f"a /stream message starts with {STREAM_MAGIC!r} and version {STREAM_VERSION}; "
            f"got {magic!r} and version {version}"
        )
    if flags & ~STREAM_FLAG_ODOMETRY:
        raise StreamHeaderError(f"unknown header flags {flags:#x} (1: odometry)")
    if not flags & STREAM_FLAG_ODOMETRY:
        return timestamp, None
    v, omega, v_var, omega_var = twist
    return timestamp, (v, omega, v_var, omega_var)


def bundle_name(array: str, n_antennas: int) -> str:
    """The name of a bundle, its folder and its model id: ``ula-8`` for the ULA's paper subset
    of 8 antennas (what ``hynn train`` writes and what clients ask for)."""
    return f"{array.lower()}-{n_antennas}"
