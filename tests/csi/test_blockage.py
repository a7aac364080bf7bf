"""Blocked line of sight: the screen's diffraction against the textbook cases, and the channel
with and without a blocker."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from csi.blockage import Blocker, fresnel, los_factor, people_in_the_way
from csi.channel import ChannelModel, ChannelParams
from csi.geometry import grid_positions_mm
from csi.synthesis import (
    blocked_twins,
    clear_store_manifest,
    store_blockers,
    synthesise_store,
)

USER = np.array([[-0.8, 3.4, 0.5]])  # m, in the back-left square
ELEMENT = np.array([[0.0, 0.0, 1.0]])  # m, the ULA's height


def _midway(
    offset_m: float = 0.0, width_m: float = 0.4, height_m: float = 1.8, along: float = 0.5
) -> Blocker:
    """A screen ``along`` the ray (a share of it, from the user), its centre ``offset_m``
    across it."""
    mid = USER[0, :2] + along * (ELEMENT[0, :2] - USER[0, :2])
    ray = ELEMENT[0, :2] - USER[0, :2]
    across = np.array([-ray[1], ray[0]]) / np.linalg.norm(ray)
    x, y = mid + offset_m * across
    return Blocker(float(x), float(y), width_m, height_m)


def test_the_fresnel_integral_has_its_known_values() -> None:
    """C and S at 0, their limit 1/2 at infinity, odd symmetry, and C(1), S(1) from tables."""
    x = np.array([0.0, 1.0, -1.0, 50.0])
    f = fresnel(x)
    assert abs(f[0]) < 2e-3
    assert f[1].real == pytest.approx(0.7799, abs=2e-3) and -f[1].imag == pytest.approx(
        0.4383, abs=2e-3
    )
    assert f[2] == pytest.approx(-f[1])
    assert f[3] == pytest.approx(0.5 - 0.5j, abs=1e-2)


def test_a_screen_edge_on_the_ray_halves_the_field_and_a_wall_takes_it() -> None:
    """The knife edge on the ray: -6 dB; a wide tall wall across it: nearly nothing; a person
    well to one side, or behind the robot: nothing changes."""
    wide = 50.0
    edge = los_factor(USER, ELEMENT, [_midway(wide / 2, wide, 50.0)])
    assert abs(edge[0, 0]) == pytest.approx(0.5, abs=0.03)
    wall = los_factor(USER, ELEMENT, [_midway(0.0, wide, 50.0)])
    assert abs(wall[0, 0]) < 0.05
    aside = los_factor(USER, ELEMENT, [_midway(3.0)])
    assert abs(aside[0, 0] - 1) < 0.02
    behind = Blocker(float(USER[0, 0]) - 0.3, float(USER[0, 1]) + 0.5)
    assert los_factor(USER, ELEMENT, [behind])[0, 0] == 1.0
    # a 0.4 m body: partial halfway (narrower than the first Fresnel zone's 0.6 m there), deep
    # right in front of the robot (wider than the zone's 0.3 m there)
    halfway = abs(los_factor(USER, ELEMENT, [_midway()])[0, 0])
    close = abs(los_factor(USER, ELEMENT, [_midway(along=0.08)])[0, 0])
    assert close < 0.3 < halfway < 0.9


def test_a_blocker_lowers_the_power_of_whoever_is_behind_it_only() -> None:
    """Frames without a blocker are the channel's own, bit for bit; a person between a robot
    and the array takes power from that robot's frame and leaves another's alone."""
    model = ChannelModel()
    here = np.array([[-800.0, 3400.0], [900.0, 1800.0]])
    plain = model.csi(here)
    np.testing.assert_array_equal(model.csi(here, blockers=()), plain)
    person = _midway(along=0.08)
    blocked = model.csi(here, blockers=[person])
    power = (np.abs(blocked) ** 2).mean(axis=(1, 2)) / (np.abs(plain) ** 2).mean(axis=(1, 2))
    assert power[0] < 0.8 and power[1] == pytest.approx(1.0, abs=1e-3)
    cabinet = ChannelModel(params=ChannelParams(blockers=((person.x_m, person.y_m, 0.4, 1.8),)))
    np.testing.assert_allclose(cabinet.csi(here), blocked, rtol=1e-5, atol=1e-6)
    assert "blockers" not in ChannelParams().to_dict()
    with pytest.raises(ValueError, match="blocker"):
        ChannelParams(blockers=((0.0, 1.0, -0.4, 1.8),))


def test_a_store_with_people_keeps_its_clear_rows_and_adds_blocked_ones(tmp_path: Path) -> None:
    """``blockage_share`` appends a blocked row at a seeded share of the positions: the clear
    rows are the store made without it, and each blocked row has a person standing between its
    position and the array, who takes power from the line of sight."""
    positions = grid_positions_mm(100.0)[:200]
    clear = synthesise_store(tmp_path / "clear", positions_mm=positions)
    people = synthesise_store(tmp_path / "people", positions_mm=positions, blockage_share=0.5)
    twins = blocked_twins(200, 0.5, seed=0)
    assert 60 < len(twins) < 140 and len(people) == 200 + len(twins)
    blockage = people.manifest["blockage"]
    assert blockage["share"] == 0.5 and blockage["clear_rows"] == 200
    # the clear rows' checksums are those of the store made without people, file for file
    assert clear_store_manifest(people.manifest) == clear.manifest
    assert "blockage" not in clear.manifest and store_blockers(clear) is None
    assert clear_store_manifest(clear.manifest) is None
    assert np.array_equal(people.frames(slice(0, 200)), clear.frames(slice(None)))
    assert np.array_equal(people.xy_mm[200:], clear.xy_mm[twins])
    blockers = store_blockers(people)
    assert blockers is not None and blockers.shape == (len(people), 4)
    assert np.isnan(blockers[:200]).all() and not np.isnan(blockers[200:]).any()
    # each person stands between the position and the array (y = 0), within the sidestep
    assert np.all((blockers[200:, 1] > 0.0) & (blockers[200:, 1] < people.xy_mm[200:, 1] / 1e3))
    power = (np.abs(people.frames(slice(200, None))) ** 2).mean(axis=(1, 2))
    before = (np.abs(clear.frames(twins)) ** 2).mean(axis=(1, 2))
    assert np.median(power / before) < 0.95 and np.mean(power < before) > 0.8


def test_people_are_drawn_from_the_seed_alone() -> None:
    xy = np.array([[-0.8, 3.4], [0.5, 2.0]])
    antennas = np.array([[0.0, 0.0, 1.0], [0.5, 0.0, 1.0]])
    a, b = people_in_the_way(xy, antennas, 0), people_in_the_way(xy, antennas, 0)
    assert np.array_equal(a, b) and not np.array_equal(a, people_in_the_way(xy, antennas, 1))
    with pytest.raises(ValueError, match="share"):
        blocked_twins(10, 0.0, seed=0)
