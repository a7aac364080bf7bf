"""The report's figures: the worlds and routes, estimated paths, errors over time, latency.

They use matplotlib's Agg backend (files only, no display).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from csi import paper
from simulator_client.records import RunKey, RunRecord
from simulator_client.route import simulate
from simulator_client.scores import by_key, grid_axes
from simulator_client.world import load_case

_COLOURS = {
    "raw": "tab:red",
    "paper": "tab:orange",
    "tuned": "tab:green",
    "tuned+odometry": "tab:purple",
    "mcl": "tab:olive",
    "mcl+odometry": "tab:brown",
    "adaptive": "tab:cyan",
    "true": "tab:blue",
}


def _segments(xy: np.ndarray, t: np.ndarray, kidnap_t: float | None) -> list[np.ndarray]:
    """Split a path at the kidnapping so that no line is drawn across the jump."""
    if kidnap_t is None:
        return [xy]
    cut = int(np.searchsorted(t, kidnap_t))
    return [xy[:cut], xy[cut:]]


def _pyplot() -> Any:
    """matplotlib.pyplot on the Agg backend (files only, no display)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _draw_world(ax: Any, world: Any) -> None:
    """The inner walls and the boxes of a case."""
    (x0, x1), (y0, y1) = world.arena.free_x, world.arena.free_y
    ax.plot([x0, x1, x1, x0, x0], [y0, y0, y1, y1, y0], color="black", lw=1)
    for box in world.obstacles:
        c = box.corners()
        ax.fill(c[:, 0], c[:, 1], color="0.6")


def _legend(fig: Any, ax: Any) -> None:
    """One legend for the figure, each label once."""
    handles, labels = ax.get_legend_handles_labels()
    unique = dict(zip(labels, handles, strict=False))
    if not unique:
        return
    fig.legend(unique.values(), unique.keys(), loc="upper center", ncol=len(unique))


def _save(plt: Any, fig: Any, path: Path) -> Path:
    fig.savefig(path, dpi=80)
    plt.close(fig)
    return path


#: Estimates are shown up to this far outside the arena (m); beyond, the view would be all void.
_VIEW_MARGIN_M = 1.0


def _view(world: Any, runs: Sequence[RunRecord]) -> tuple[tuple[float, float], ...]:
    """Axis limits: the arena, widened to hold the bulk (2..98 %) of the estimates."""
    (x0, x1), (y0, y1) = world.arena.free_x, world.arena.free_y
    pts = [r.raw_xy_m for r in runs] + [r.filtered_xy_m for r in runs if r.filtered]
    if pts:
        xy = np.concatenate(pts)
        xy = xy[np.isfinite(xy).all(axis=1)]
        if len(xy):
            lo, hi = np.percentile(xy, [2, 98], axis=0)
            x0, y0 = (
                max(min(x0, lo[0]), x0 - _VIEW_MARGIN_M),
                max(min(y0, lo[1]), y0 - _VIEW_MARGIN_M),
            )
            x1, y1 = (
                min(max(x1, hi[0]), x1 + _VIEW_MARGIN_M),
                min(max(y1, hi[1]), y1 + _VIEW_MARGIN_M),
            )
    return (x0 - 0.05, x1 + 0.05), (y0 - 0.05, y1 + 0.05)


def plot_cases(cases: Sequence[str], out: Path) -> Path:
    """The worlds and our true routes (start marked, kidnapping jump dotted)."""
    plt = _pyplot()
    fig, axes = plt.subplots(1, len(cases), figsize=(4.2 * len(cases), 4.4), squeeze=False)
    for ax, case in zip(axes[0], cases, strict=True):
        world, route = load_case(case), simulate(case)
        _draw_world(ax, world)
        segments = _segments(route.xy_m, route.t_s, world.kidnap_t_s)
        for seg in segments:
            ax.plot(seg[:, 0], seg[:, 1], color=_COLOURS["true"], lw=2)
        if len(segments) == 2:
            jump = np.stack([segments[0][-1], segments[1][0]])
            ax.plot(jump[:, 0], jump[:, 1], ":", color="black", lw=1, label="kidnapping")
            ax.legend(loc="lower left", fontsize=8)
        ax.plot(*route.xy_m[0], "o", color="tab:green")
        ax.plot(*route.xy_m[-1], "s", color="tab:red")
        ax.set_aspect("equal")
        ax.set_title(
            f"{case}: {1000 * route.path_length_m():.0f} mm in {world.duration_s:.0f} s "
            f"(paper {paper.PATH_LENGTH_MM[case]:.0f})",
            fontsize=9,
        )
        ax.tick_params(labelsize=7)
    fig.tight_layout()
    return _save(plt, fig, out / "routes.png")


def _panel_title(ax: Any, case: str, n: int, noise: str) -> None:
    ax.set_title(f"{case}, {n} antennas, noise {noise}", fontsize=9)
    ax.tick_params(labelsize=7)


def _finish_grid(fig: Any, axes: Any, xlabel: str, ylabel: str, top: float) -> None:
    """One legend for the grid of panels, shared axis labels, room for the legend on top."""
    _legend(fig, axes[0][0])
    fig.supxlabel(xlabel)
    fig.supylabel(ylabel)
    fig.tight_layout(rect=(0, 0, 1, top))


def plot_routes(records: Sequence[RunRecord], case: str, out: Path) -> Path:
    """True path, raw estimates dashed, filtered solid: one panel per noise and antenna count."""
    plt = _pyplot()
    _, noises, antennas, kalman = grid_axes(records)
    idx = by_key(records)
    world = load_case(case)
    route = simulate(case)
    fig, axes = plt.subplots(
        len(noises), len(antennas), figsize=(3.6 * len(antennas), 3.6 * len(noises)), squeeze=False
    )
    for i, noise in enumerate(noises):
        for j, n in enumerate(antennas):
            ax = axes[i][j]
            _draw_world(ax, world)
            for seg in _segments(route.xy_m, route.t_s, world.kidnap_t_s):
                ax.plot(seg[:, 0], seg[:, 1], color=_COLOURS["true"], lw=2, label="true")
            runs = [idx[k] for k in (RunKey(case, noise, n, m) for m in kalman) if k in idx]
            if runs:
                r0 = runs[0]
                for seg in _segments(r0.raw_xy_m, r0.t_s, r0.kidnap_t_s):
                    ax.plot(seg[:, 0], seg[:, 1], "--", color=_COLOURS["raw"], lw=1, label="raw")
            for r in runs:
                if r.filtered:
                    for seg in _segments(r.filtered_xy_m, r.t_s, r.kidnap_t_s):
                        ax.plot(
                            seg[:, 0],
                            seg[:, 1],
                            color=_COLOURS[r.key.kalman],
                            lw=1.2,
                            label=f"Kalman {r.key.kalman}",
                        )
            (ax_x0, ax_x1), (ax_y0, ax_y1) = _view(world, runs)
            ax.set_xlim(ax_x0, ax_x1)
            ax.set_ylim(ax_y0, ax_y1)
            ax.set_aspect("equal")
            _panel_title(ax, case, n, noise)
    _finish_grid(fig, axes, "x (m, dataset frame)", "y (m)", top=0.97)
    return _save(plt, fig, out / f"route_{case}.png")


def plot_errors(records: Sequence[RunRecord], case: str, out: Path) -> Path:
    """Error over time, raw and each filter; the kidnapping marked. The unblocked runs, or
    (a grid of blocked runs only) those of the case's first blockage."""
    plt = _pyplot()
    _, noises, antennas, kalman = grid_axes(records)
    idx = by_key(records)
    blockages = [r.key.blockage for r in records if r.key.case == case]
    shown = "none" if "none" in blockages else blockages[0]
    fig, axes = plt.subplots(
        len(noises),
        len(antennas),
        figsize=(3.8 * len(antennas), 2.6 * len(noises)),
        squeeze=False,
        sharex=True,
    )
    for i, noise in enumerate(noises):
        for j, n in enumerate(antennas):
            ax = axes[i][j]
            keys = (RunKey(case, noise, n, m, shown) for m in kalman)
            runs = [idx[k] for k in keys if k in idx]
            if runs:
                ax.plot(
                    runs[0].t_s,
                    runs[0].errors_mm("raw"),
                    "--",
                    color=_COLOURS["raw"],
                    lw=1,
                    label="raw",
                )
                if runs[0].kidnap_t_s is not None:
                    ax.axvline(
                        runs[0].kidnap_t_s, color="black", lw=0.8, ls=":", label="kidnapping"
                    )
            for r in runs:
                if r.filtered:
                    ax.plot(
                        r.t_s,
                        r.errors_mm(),
                        color=_COLOURS[r.key.kalman],
                        lw=1.2,
                        label=f"Kalman {r.key.kalman}",
                    )
            _panel_title(ax, case, n, noise)
    _finish_grid(fig, axes, "simulated time (s)", "error (mm)", top=0.96)
    return _save(plt, fig, out / f"error_{case}.png")


def plot_latency(records: Sequence[RunRecord], out: Path) -> Path:
    """Box plot of the measured latency per antenna count: server-side and round trip."""
    plt = _pyplot()
    _, _, antennas, _ = grid_axes(records)
    server = [
        np.concatenate([r.server_latency_ms for r in records if r.key.n_antennas == n])
        for n in antennas
    ]
    rtt = [
        np.concatenate([r.round_trip_ms for r in records if r.key.n_antennas == n])
        for n in antennas
    ]
    fig, axes = plt.subplots(1, 2, figsize=(10, 4), sharey=True)
    for ax, data, title in ((axes[0], server, "server-side"), (axes[1], rtt, "round trip")):
        ax.boxplot(data, showfliers=False)
        ax.set_xticks(range(1, len(antennas) + 1), [str(n) for n in antennas])
        ax.set_xlabel("antennas")
        ax.set_title(f"/locate latency, {title}")
        ax.grid(axis="y", alpha=0.3)
    axes[0].set_ylabel("ms")
    fig.tight_layout()
    return _save(plt, fig, out / "latency.png")
