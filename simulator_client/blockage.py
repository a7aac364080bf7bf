"""Blockage events of a run: a person crossing between the robot and the array, a cabinet.

The events are data of a world (``worlds/tc*.json``, field ``blockage``); the line of sight's
shadow is :mod:`csi.blockage`'s (a thin absorbing screen on the floor, only the line of sight
blocked). What moves and when, with these assumptions:

- **person**: a 0.4 m x 1.8 m body walking at constant speed along the line ``y = walk_y_m``
  outside the arena's near wall (between the arena and the array), in +x. At ``t_s`` its
  centre is on the line from the robot's true position then to the array's centre; it is in
  the room for ``in_view_s`` around that time and nowhere else, so frames outside that
  window are exactly the unblocked ones.
- **cabinet**: a screen standing for good outside the arena's near wall, in one world (TC2):
  the robot's route is the same as without it, and only the frames whose line of sight it
  crosses lose power.

A frame counts as *blocked* when its line-of-sight power, averaged over the antennas used,
is down by :data:`BLOCKED_DB` or more.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from csi.blockage import Blocker, los_factor
from csi.channel import ChannelParams
from csi.geometry import ArrayName, antenna_indices, array_geometry
from simulator_client.grid_options import BLOCKAGES

#: Line-of-sight power loss (dB, mean over the used antennas) from which a frame is blocked.
BLOCKED_DB = 3.0

#: One tuple of blockers per frame (or per route step).
BlockerSets = Sequence[tuple[Blocker, ...]]


@dataclass(frozen=True)
class Crossing:
    """A person walking across the robot-array line (see the module's docstring)."""

    t_s: float
    walk_y_m: float
    speed_m_s: float
    in_view_s: float
    width_m: float = 0.4
    height_m: float = 1.8

    @classmethod
    def from_json(cls, raw: dict[str, Any]) -> Crossing:
        return cls(**{k: float(v) for k, v in raw.items()})

    def blockers(
        self, t_s: np.ndarray, xy_m: np.ndarray, array: ArrayName
    ) -> list[tuple[Blocker, ...]]:
        """The person (or nothing) at each time of a route (``t_s`` [N], ``xy_m`` [N, 2])."""
        k = int(np.argmin(np.abs(t_s - self.t_s)))
        centre = array_geometry(array).positions_mm.mean(axis=0)[:2] / 1000.0
        robot = xy_m[k]
        share = (self.walk_y_m - robot[1]) / (centre[1] - robot[1])
        x_cross = robot[0] + share * (centre[0] - robot[0])
        out: list[tuple[Blocker, ...]] = []
        for t in t_s:
            dt = float(t) - self.t_s
            if abs(dt) > self.in_view_s / 2:
                out.append(())
            else:
                x = x_cross + self.speed_m_s * dt
                out.append((Blocker(x, self.walk_y_m, self.width_m, self.height_m),))
        return out


def cabinet_of(raw: dict[str, Any]) -> Blocker:
    """A world's cabinet: ``x_m``, ``y_m``, ``width_m``, ``height_m``."""
    return Blocker(
        float(raw["x_m"]), float(raw["y_m"]), float(raw["width_m"]), float(raw["height_m"])
    )


def blocker_sets(
    events: dict[str, Any], blockage: str, t_s: np.ndarray, xy_m: np.ndarray, array: ArrayName
) -> list[tuple[Blocker, ...]]:
    """The blockers standing in the room at each of a route's times, for one blockage option
    of a world's ``events`` (its ``blockage`` field)."""
    if blockage not in BLOCKAGES:
        raise ValueError(f"unknown blockage {blockage!r}; expected one of {', '.join(BLOCKAGES)}")
    if blockage == "none":
        return [()] * len(t_s)
    if blockage not in events:
        raise ValueError(f"this world has no {blockage} (its blockage events: {sorted(events)})")
    if blockage == "person":
        return Crossing.from_json(events["person"]).blockers(t_s, xy_m, array)
    return [(cabinet_of(events["cabinet"]),)] * len(t_s)


def los_power(
    xy_m: np.ndarray,
    sets: BlockerSets,
    array: ArrayName,
    n_antennas: int,
    user_height_m: float = ChannelParams().user_height_m,
) -> np.ndarray:
    """Each frame's line-of-sight power [F] relative to the unblocked one, averaged over the
    antennas used (1 where nothing stands in the room)."""
    antennas = array_geometry(array).positions_mm[list(antenna_indices(array, n_antennas))] / 1e3
    out = np.ones(len(xy_m))
    for i, blockers in enumerate(sets):
        if blockers:
            user = np.array([[xy_m[i, 0], xy_m[i, 1], user_height_m]])
            out[i] = float(np.mean(np.abs(los_factor(user, antennas, blockers)) ** 2))
    return out


def is_blocked(power: np.ndarray) -> np.ndarray:
    """Frames whose line-of-sight power is down by :data:`BLOCKED_DB` or more."""
    return np.asarray(power) <= 10 ** (-BLOCKED_DB / 10)


def runs_of_equal(sets: BlockerSets) -> list[tuple[int, int]]:
    """``[start, stop)`` of each run of consecutive frames with the same blockers: the frames
    one channel evaluation can take together."""
    out, start = [], 0
    for i in range(1, len(sets) + 1):
        if i == len(sets) or sets[i] != sets[start]:
            out.append((start, i))
            start = i
    return out
