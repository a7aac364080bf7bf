"""The paper's three worlds: a walled 1.25 m square of the dataset, boxes, start poses, kidnapping.

The facts live in ``worlds/*.json`` (transcribed from the paper's Webots worlds); this module
loads them into small frozen dataclasses and answers the two geometric questions the simulator
asks: how far does a ray travel before it hits a wall or a box, and does the robot's disc
overlap anything. Units are metres and radians in the dataset frame, so ``1000 * (x, y)`` is a
position of the CSI store.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from functools import cache, cached_property
from pathlib import Path
from typing import Any

import numpy as np

from csi.paper import CASES


@dataclass(frozen=True)
class Pose:
    """A planar pose: position (m) and heading (rad, counter-clockwise from +x)."""

    x: float
    y: float
    yaw: float

    @classmethod
    def from_json(cls, raw: dict[str, Any]) -> Pose:
        return cls(float(raw["x"]), float(raw["y"]), float(raw["yaw_rad"]))


@dataclass(frozen=True)
class Box:
    """A square obstacle of side ``size`` centred at (x, y), rotated by ``yaw``."""

    x: float
    y: float
    size: float
    yaw: float = 0.0

    def to_local(self, points: np.ndarray) -> np.ndarray:
        """World points [..., 2] -> the box's own frame (centre at 0, axes along its sides)."""
        c, s = np.cos(self.yaw), np.sin(self.yaw)
        d = np.asarray(points, dtype=float) - (self.x, self.y)
        return np.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]], -1)

    def distance(self, points: np.ndarray) -> np.ndarray:
        """Euclidean distance from points [..., 2] to the box (0 inside)."""
        local = np.abs(self.to_local(points)) - self.size / 2
        return np.linalg.norm(np.maximum(local, 0.0), axis=-1)

    def corners(self) -> np.ndarray:
        """The four corners [4, 2], counter-clockwise (for drawing)."""
        h = self.size / 2
        local = np.array([[-h, -h], [h, -h], [h, h], [-h, h]])
        c, s = np.cos(self.yaw), np.sin(self.yaw)
        return local @ np.array([[c, s], [-s, c]]) + (self.x, self.y)


@dataclass(frozen=True)
class Arena:
    """The free floor inside the walls: x in ``free_x``, y in ``free_y`` (inner wall faces)."""

    free_x: tuple[float, float]
    free_y: tuple[float, float]
    simulation_step_s: float

    def contains_disc(self, x: float, y: float, radius: float) -> bool:
        (x0, x1), (y0, y1) = self.free_x, self.free_y
        return x0 + radius <= x <= x1 - radius and y0 + radius <= y <= y1 - radius


@dataclass(frozen=True)
class Case:
    """One test case: obstacles, start pose, duration and the optional kidnapping."""

    name: str
    description: str
    arena: Arena
    start: Pose
    duration_s: float
    obstacles: tuple[Box, ...]
    kidnap_t_s: float | None
    kidnap_pose: Pose | None
    avoidance: bool
    path_length_mm_in_paper: float
    #: Blockage events of the world by name (``person``, ``cabinet``), as the JSON holds them
    #: (read by :mod:`simulator_client.blockage`).
    blockage: dict[str, Any] = field(default_factory=dict, hash=False)

    @property
    def blockages(self) -> tuple[str, ...]:
        """The blockage options this world can run: ``none`` and its events."""
        return ("none", *sorted(self.blockage))

    @cached_property
    def _boxes(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Obstacles as arrays: centres [B, 2], cos and sin of their yaw [B], half sides [B]."""
        b = self.obstacles
        return (
            np.array([(o.x, o.y) for o in b]).reshape(-1, 2),
            np.cos([o.yaw for o in b]),
            np.sin([o.yaw for o in b]),
            np.array([o.size / 2 for o in b]),
        )

    def disc_is_free(self, x: float, y: float, radius: float) -> bool:
        """True when a disc at (x, y) lies inside the walls and touches no box."""
        if not self.arena.contains_disc(x, y, radius):
            return False
        if not self.obstacles:
            return True
        centre, c, s, h = self._boxes
        dx, dy = x - centre[:, 0], y - centre[:, 1]
        lx = np.maximum(np.abs(c * dx + s * dy) - h, 0.0)
        ly = np.maximum(np.abs(-s * dx + c * dy) - h, 0.0)
        return bool((np.hypot(lx, ly) >= radius).all())

    def ray_distances(self, origins: np.ndarray, directions: np.ndarray) -> np.ndarray:
        """Distance along each ray (origins, unit directions [R, 2]) to the first wall or box."""
        o = np.asarray(origins, dtype=float)
        d = np.asarray(directions, dtype=float)
        walls = _exit_distance(o, d, self.arena.free_x, self.arena.free_y)
        if not self.obstacles:
            return walls
        return np.minimum(walls, _box_entry_distances(self._boxes, o, d).min(axis=1))


def _exit_distance(
    o: np.ndarray, d: np.ndarray, xs: tuple[float, float], ys: tuple[float, float]
) -> np.ndarray:
    """How far rays starting inside an axis-aligned rectangle travel before leaving it."""
    out = np.full(len(o), np.inf)
    for axis, (lo, hi) in enumerate((xs, ys)):
        with np.errstate(divide="ignore", invalid="ignore"):
            t = np.where(d[:, axis] > 0, (hi - o[:, axis]) / d[:, axis], np.inf)
            t = np.where(d[:, axis] < 0, (lo - o[:, axis]) / d[:, axis], t)
        out = np.minimum(out, t)
    return np.maximum(out, 0.0)  # an origin already outside the walls reads zero


def _box_entry_distances(
    boxes: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray], o: np.ndarray, d: np.ndarray
) -> np.ndarray:
    """Slab test of every ray against every box in the box's frame: [R, B] distances to
    entry, 0 from inside, inf on a miss."""
    centre, c, s, h = boxes
    rel = o[:, None, :] - centre[None]  # [R, B, 2]
    lo = np.stack([c * rel[..., 0] + s * rel[..., 1], -s * rel[..., 0] + c * rel[..., 1]], -1)
    ld = np.stack(
        [c * d[:, None, 0] + s * d[:, None, 1], -s * d[:, None, 0] + c * d[:, None, 1]], -1
    )
    hh = h[None, :, None]
    with np.errstate(divide="ignore", invalid="ignore"):
        t1 = (-hh - lo) / ld
        t2 = (hh - lo) / ld
    parallel = ld == 0
    inside_slab = np.abs(lo) <= hh
    near = np.where(parallel, np.where(inside_slab, -np.inf, np.inf), np.minimum(t1, t2))
    far = np.where(parallel, np.where(inside_slab, np.inf, -np.inf), np.maximum(t1, t2))
    t_in, t_out = near.max(axis=-1), far.min(axis=-1)
    hit = (t_out >= t_in) & (t_out >= 0)
    return np.where(hit, np.maximum(t_in, 0.0), np.inf)


def _read(name: str) -> dict[str, Any]:
    # Next to this module (package data in a wheel, the source tree in an editable install).
    text = (Path(__file__).resolve().parent / "worlds" / name).read_text()
    data: dict[str, Any] = json.loads(text)
    return data


@cache
def load_arena() -> Arena:
    raw = _read("arena.json")
    return Arena(
        free_x=(float(raw["free_x"][0]), float(raw["free_x"][1])),
        free_y=(float(raw["free_y"][0]), float(raw["free_y"][1])),
        simulation_step_s=float(raw["simulation_step_s"]),
    )


@cache
def load_case(name: str) -> Case:
    """One of the paper's test cases, ``TC1``, ``TC2`` or ``TC3`` (case-insensitive)."""
    key = name.upper()
    if key not in CASES:
        raise ValueError(f"unknown test case {name!r}; expected one of {', '.join(CASES)}")
    raw = _read(f"{key.lower()}.json")
    kidnap = raw.get("kidnap")
    return Case(
        name=key,
        description=raw["description"],
        arena=load_arena(),
        start=Pose.from_json(raw["start"]),
        duration_s=float(raw["duration_s"]),
        obstacles=tuple(
            Box(float(b["x"]), float(b["y"]), float(b["size"]), float(b["yaw_rad"]))
            for b in raw["obstacles"]
        ),
        kidnap_t_s=float(kidnap["t_s"]) if kidnap else None,
        kidnap_pose=Pose.from_json(kidnap) if kidnap else None,
        avoidance=bool(raw["avoidance"]),
        path_length_mm_in_paper=float(raw["path_length_mm_in_paper"]),
        blockage=dict(raw.get("blockage") or {}),
    )


def load_robot_facts() -> dict[str, Any]:
    """The e-puck2's transcribed facts (``worlds/epuck2.json``)."""
    return _read("epuck2.json")
