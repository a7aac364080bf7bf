"""The wire protocol that the service and its clients share (:mod:`wire`)."""

from __future__ import annotations

import dataclasses
import struct

import pytest

from wire import (
    ODOMETRY_FIELDS,
    ODOMETRY_QUERY,
    STREAM_HEADER,
    StreamHeaderError,
    pack_stream_header,
    unpack_stream_header,
)


def test_a_stream_header_round_trips_with_and_without_odometry() -> None:
    twist = (0.05, -0.5, 1e-4, 2e-3)
    t, odometry = unpack_stream_header(pack_stream_header(12.5, twist) + b"features")
    assert t == 12.5 and odometry == pytest.approx(twist)  # float32 on the wire
    assert unpack_stream_header(pack_stream_header(3.0)) == (3.0, None)
    # the layout docs/api.md documents, written out
    documented = struct.pack("<4sBBHd4f", b"HYNS", 1, 1, 0, 12.5, *twist)
    assert pack_stream_header(12.5, twist) == documented and STREAM_HEADER.size == 32


@pytest.mark.parametrize(
    ("message", "says"),
    [
        (b"HYNS", "32-byte header"),
        (struct.pack("<4sBBHd4f", b"NOPE", 1, 0, 0, 0.0, 0, 0, 0, 0), "starts with b'HYNS'"),
        (struct.pack("<4sBBHd4f", b"HYNS", 2, 0, 0, 0.0, 0, 0, 0, 0), "version 2"),
        (struct.pack("<4sBBHd4f", b"HYNS", 1, 6, 0, 0.0, 0, 0, 0, 0), "unknown header flags"),
    ],
)
def test_a_bad_stream_header_says_what_is_wrong(message: bytes, says: str) -> None:
    with pytest.raises(StreamHeaderError, match=says):
        unpack_stream_header(message)


def test_both_sides_name_the_odometry_fields_as_the_protocol_does() -> None:
    from service.api.schemas import Odometry
    from simulator_client.messages import Twist

    assert tuple(Odometry.model_fields) == ODOMETRY_FIELDS
    assert tuple(f.name for f in dataclasses.fields(Twist)) == ODOMETRY_FIELDS
    assert list(Twist(1.0, 2.0, 3.0, 4.0).to_query()) == list(ODOMETRY_QUERY)


def test_the_filter_modes_are_the_services() -> None:
    """Clients name the modes the service's sessions accept, no more and no fewer."""
    from typing import get_args

    from service.tracking.config import KalmanMode
    from wire import FILTER_MODES

    assert set(FILTER_MODES) == set(get_args(KalmanMode))
