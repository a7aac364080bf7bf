"""The experiment report: the paper's three tables in its layout, ours beside its, and plots.

Metrics: mean Euclidean error (the paper's ME), its 90th percentile, and two times after the
kidnapping, each from the jump until the estimate's error falls below a bar and stays there for
:data:`RECOVERY_HOLD` consecutive frames: the **recovery** time, back to its own accuracy
(``max(100 mm, 2 x its median error before the jump)``), and the **re-localisation** time, back
to the accuracy of the CSI it runs on (``max(100 mm, 2 x the raw fixes' median error before the
jump)``, one bar for every filter of a run). A filter that tracked within 10 mm before the jump
has only the new place's fixes after it, as a worse one has: the first time asks whether it is
as good as before, the second whether it found the robot. Plots use matplotlib's Agg backend
(no display).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np

from csi import paper
from simulator_client.experiment import RunKey, RunRecord
from simulator_client.robot import epuck2
from simulator_client.route import simulate
from simulator_client.world import load_case

RECOVERY_HOLD = 3
RECOVERY_FLOOR_MM = 100.0
_KALMAN_LABEL = {
    "off": "off (raw)",
    "paper": "paper",
    "tuned": "tuned",
    "tuned+odometry": "tuned + odometry",
}
_PAPER_KALMAN = {"off": False, "paper": True}  # which of the paper's rows each option matches
_COLOURS = {
    "raw": "tab:red",
    "paper": "tab:orange",
    "tuned": "tab:green",
    "tuned+odometry": "tab:purple",
    "true": "tab:blue",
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


def _index(records: Sequence[RunRecord]) -> dict[RunKey, RunRecord]:
    return {r.key: r for r in records}


def _axes(records: Sequence[RunRecord]) -> tuple[list[str], list[str], list[int], list[str]]:
    order = {"none": 0, "low": 1, "medium": 2, "high": 3}
    order.update({"off": 0, "paper": 1, "tuned": 2, "tuned+odometry": 3})
    keys = [r.key for r in records]
    cases = sorted({k.case for k in keys})
    noises = sorted({k.noise for k in keys}, key=lambda n: order.get(n, 9))
    antennas = sorted({k.n_antennas for k in keys})
    kalman = sorted({k.kalman for k in keys}, key=lambda n: order.get(n, 9))
    return cases, noises, antennas, kalman


def _fmt(value: float | None, digits: int = 1) -> str:
    return "—" if value is None or not np.isfinite(value) else f"{value:.{digits}f}"


def mean_error_table(records: Sequence[RunRecord], case: str) -> str:
    """The paper's layout: noise x Kalman rows, antenna columns; ours beside the paper's."""
    _, noises, antennas, kalman = _axes(records)
    idx = _index(records)
    head = ["noise", "Kalman"]
    for n in antennas:
        head += [f"{n} ours", f"{n} paper"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for noise in noises:
        for k in kalman:
            row = [noise, _KALMAN_LABEL[k]]
            for n in antennas:
                rec = idx.get(RunKey(case, noise, n, k))
                ours = summarise(rec).mean_mm if rec else None
                theirs = (
                    paper.paper_mean_error(case, noise, _PAPER_KALMAN[k], n)
                    if k in _PAPER_KALMAN
                    else None
                )
                row += [_fmt(ours), _fmt(theirs, 2)]
            lines.append("| " + " | ".join(row) + " |")
    return "\n".join(lines)


def metric_table(
    records: Sequence[RunRecord],
    case: str,
    metric: Literal["p90", "recovery", "relocalisation"],
) -> str:
    """Ours only, same layout: ``p90`` (mm), ``recovery`` or ``relocalisation`` (s after the
    kidnapping)."""
    if metric not in ("p90", "recovery", "relocalisation"):
        raise ValueError(f"unknown metric {metric!r}")
    _, noises, antennas, kalman = _axes(records)
    idx = _index(records)
    head = ["noise", "Kalman", *(f"{n} antennas" for n in antennas)]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for noise in noises:
        for k in kalman:
            row = [noise, _KALMAN_LABEL[k]]
            for n in antennas:
                rec = idx.get(RunKey(case, noise, n, k))
                if rec is None:
                    row.append("—")
                elif metric == "p90":
                    row.append(_fmt(summarise(rec).p90_mm))
                else:
                    summary = summarise(rec)
                    s = summary.recovery_s if metric == "recovery" else summary.relocalisation_s
                    row.append("not recovered" if s is None else f"{s:.2f}")
            lines.append("| " + " | ".join(row) + " |")
    return "\n".join(lines)


def tuned_vs_raw(
    records: Sequence[RunRecord], option: str = "tuned", fraction: float = 1.0
) -> tuple[int, int, list[str]]:
    """Cells where ``option``'s mean error is at or below ``fraction`` x the raw one:
    (ok, total, misses)."""
    idx = _index(records)
    ok, total, misses = 0, 0, []
    for key, rec in idx.items():
        if key.kalman != option:
            continue
        raw = idx.get(RunKey(key.case, key.noise, key.n_antennas, "off"))
        raw_mm = summarise(raw).mean_mm if raw else float(rec.errors_mm("raw").mean())
        tuned_mm = summarise(rec).mean_mm
        total += 1
        if tuned_mm <= fraction * raw_mm:
            ok += 1
        else:
            misses.append(
                f"{key.case} {key.noise} {key.n_antennas} antennas: "
                f"{_KALMAN_LABEL.get(option, option)} {tuned_mm:.1f} mm vs raw {raw_mm:.1f} mm"
            )
    return ok, total, misses


def latency_table(records: Sequence[RunRecord]) -> str:
    _, _, antennas, _ = _axes(records)
    lines = [
        "| antennas | frames | server p50 ms | server p90 ms | server p99 ms "
        "| round trip p50 ms | round trip p99 ms |",
        "|---|---|---|---|---|---|---|",
    ]
    for n in antennas:
        s = np.concatenate([r.server_latency_ms for r in records if r.key.n_antennas == n])
        rt = np.concatenate([r.round_trip_ms for r in records if r.key.n_antennas == n])
        p = np.percentile
        lines.append(
            f"| {n} | {len(s)} | {p(s, 50):.2f} | {p(s, 90):.2f} | {p(s, 99):.2f} "
            f"| {p(rt, 50):.2f} | {p(rt, 99):.2f} |"
        )
    return "\n".join(lines)


def describe_models(models: Sequence[dict[str, Any]], antennas: Sequence[int], array: str) -> str:
    """One line on the service's bundles: ids, training store and their own test error."""
    parts = []
    for m in models:
        if m.get("array") != array or m.get("n_antennas") not in antennas:
            continue
        fp32 = (m.get("test_metrics") or {}).get("fp32") or {}
        training = m.get("training") or {}
        store = (training.get("store") or {}).get("manifest") or {}
        grid = store.get("grid") or {}
        data = (
            f"{store.get('source', '?')} store of {store.get('n_positions', '?')} positions "
            f"({grid.get('pitch_mm', '?')} mm grid)"
            if store
            else "an unrecorded store"
        )
        split = training.get("split") or {}
        parts.append(
            f"{m['model_id']} ({training.get('method', '?')}, served {m.get('variant', '?')}, "
            f"profile "
            f"{(training.get('profile') or {}).get('name', '?')}, "
            f"{training.get('epochs_run', '?')} epochs on {split.get('train', '?')} rows of a "
            f"{data}; its own test ME {_fmt(fp32.get('mean_error_mm'))} mm)"
        )
    return "; ".join(parts) or "none matching"


def machine() -> str:
    import os
    import platform

    return f"{platform.machine()} {platform.system()}, {os.cpu_count()} CPU cores, no GPU used"


# --- plots --------------------------------------------------------------------------------------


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
    _, noises, antennas, kalman = _axes(records)
    idx = _index(records)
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
    """Error over time, raw and each filter; the kidnapping marked."""
    plt = _pyplot()
    _, noises, antennas, kalman = _axes(records)
    idx = _index(records)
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
            runs = [idx[k] for k in (RunKey(case, noise, n, m) for m in kalman) if k in idx]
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
    _, _, antennas, _ = _axes(records)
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


# --- the Markdown --------------------------------------------------------------------------------

_TITLES = {
    "TC1": "Experiment 1 (TC1): straight line at constant speed",
    "TC2": "Experiment 2 (TC2): obstacle avoidance",
    "TC3": "Experiment 3 (TC3): obstacle avoidance with a kidnapping at t = 20 s",
}


def wheel_scale_line(records: Sequence[RunRecord], option: str) -> str | None:
    """The wheel scale the filter learnt by the end of each run, against the simulator's own
    (the world's wheel radius over the one its odometry assumes); None without such runs."""
    final = [
        float(r.wheel_scale[np.isfinite(r.wheel_scale)][-1])
        for r in records
        if r.key.kalman == option and r.wheel_scale is not None and np.isfinite(r.wheel_scale).any()
    ]
    if not final:
        return None
    robot = epuck2()
    true = robot.wheel_radius_m / robot.odometry.wheel_radius_m
    q = np.percentile(final, [0, 25, 50, 75, 100])
    return (
        f"Wheel scale learnt by {_KALMAN_LABEL[option]} at the end of each of {len(final)} runs "
        f"(the simulator's: {true:.3f}, its {robot.wheel_radius_m * 1000:g} mm wheels over the "
        f"odometry's {robot.odometry.wheel_radius_m * 1000:g} mm; the filter starts at 1): "
        f"median {q[2]:.3f}, quartiles {q[1]:.3f}-{q[3]:.3f}, range {q[0]:.3f}-{q[4]:.3f}."
    )


def markdown(records: Sequence[RunRecord], context: dict[str, Any], plots: Sequence[Path]) -> str:
    """The whole report. ``context`` says where the frames and models came from."""
    cases, noises, antennas, kalman = _axes(records)
    out = [
        "# HyNN-Locate: the paper's three experiments, re-run in our kinematic simulator",
        "",
        "## What is synthetic, what is measured",
        "",
        f"- **CSI**: {context.get('csi', 'unknown source')}",
        f"- **Models**: {context.get('models', 'the bundles loaded by the service')}",
        "- **Robot and routes**: our kinematic e-puck2 simulator (exact unicycle integration, "
        "0.086 s step, ray-cast IR sensors, the paper's avoidance rule at the paper's turn rate "
        "but on an arc), not Webots: routes resemble the paper's but are not identical "
        "(lengths below). Its wheel odometry: stepper counts (1,000 steps per turn), the "
        "datasheet's 20.5 mm wheel radius against the world's 20 mm wheels, drifting slip.",
        f"- **Measured here**: every estimate and latency below was measured by posting frames "
        f"to the live service at {context.get('url', '?')} ({context.get('encoding', '?')} "
        f"bodies), on {context.get('machine', 'this machine')}.",
        "- **The paper's figures** (columns 'paper') are transcribed from its Tables 3-5: they "
        "were measured on the real KU Leuven ULA data in Webots, with its own models. They are "
        "printed for comparison only; our figures are never the paper's.",
        f"- Prediction rate: {context.get('rate', '?')}; noise: the paper's Gaussian noise on "
        "modulus and argument (std = 0/10/20/30 % of each range, modulus range "
        f"{context.get('noise_range', 'fitted on the training store')}); seed "
        f"{context.get('seed', '?')}.",
        "- Kalman 'off' = the raw HyNN estimate (the paper's 'no' rows); 'paper' = the service's "
        "reproduction of the paper's filter (its 'yes' rows); 'tuned' = our gated filter on "
        "CSI alone (constant velocity, the fixes weighed by their misfit; no counterpart in "
        "the paper), options "
        f"{context.get('tuned', 'the service defaults')}; 'tuned + odometry' = the same "
        "session fed the robot's wheel odometry at every simulator step (the unicycle EKF). "
        "The filters are given the true start pose (and, with odometry, heading), as the "
        "paper's was, unless stated, and the tuned ones the arena as their area.",
        "",
        "## Routes",
        "",
        "| case | duration s | frames/run | our path mm | paper's path mm | turning on the spot "
        "| steps in contact |",
        "|---|---|---|---|---|---|---|",
    ]
    for case in cases:
        route = simulate(case)
        frames = [r for r in records if r.key.case == case]
        per_run = sorted({len(r.t_s) for r in frames})
        left, right = route.wheels_rad_s.T
        spinning = float(np.mean(np.sign(left) != np.sign(right)))
        out.append(
            f"| {case} | {load_case(case).duration_s:.0f} | "
            f"{', '.join(map(str, per_run))} | {1000 * route.path_length_m():.0f} | "
            f"{paper.PATH_LENGTH_MM[case]:.0f} | {100 * spinning:.0f} % of steps | "
            f"{int(route.contact.sum())} |"
        )
    out += [
        "",
        "Turning on the spot, as the paper's rule does, our frictionless robot spun among the "
        "boxes of TC2 for most of its steps; turning at the paper's rate on an arc it crosses "
        "them as the paper's did. TC3 without the paper's spins is longer than the paper's "
        "route. The routes are shown in `routes.png`.",
    ]
    for case in cases:
        out += [
            "",
            f"## {_TITLES[case]}",
            "",
            "Mean Euclidean error (mm): ours (synthetic) beside the paper's (real data, Webots).",
            "",
            mean_error_table(records, case),
            "",
            "90th percentile of the error (mm), ours:",
            "",
            metric_table(records, case, "p90"),
        ]
        if load_case(case).kidnap_t_s is not None:
            out += [
                "",
                f"Recovery time after the kidnapping (s of simulated time; error back below "
                f"max({RECOVERY_FLOOR_MM:.0f} mm, 2 x its pre-kidnap median) for "
                f"{RECOVERY_HOLD} consecutive frames):",
                "",
                metric_table(records, case, "recovery"),
                "",
                f"Re-localisation time after the kidnapping (s of simulated time; error back "
                f"below max({RECOVERY_FLOOR_MM:.0f} mm, 2 x the raw fixes' pre-kidnap median), "
                f"the same bar for every filter of a run, for {RECOVERY_HOLD} consecutive "
                f"frames):",
                "",
                metric_table(records, case, "relocalisation"),
            ]
    targets = (
        ("tuned", 1.0, "tuned filter (CSI only) at or below the raw error"),
        ("tuned+odometry", 0.5, "tuned filter with odometry at or below 0.5 x the raw error"),
    )
    for option, fraction, title in targets:
        ok, total, misses = tuned_vs_raw(records, option, fraction)
        if not total:
            continue
        out += [
            "",
            f"## Target: {title}",
            "",
            f"Met in {ok} of {total} cells." + ("" if not misses else " Missed:"),
        ]
        out += [f"- {m}" for m in misses]
        kidnapped = [
            summarise(r) for r in records if r.key.kalman == option and r.kidnap_t_s is not None
        ]
        if kidnapped:
            recovered = sum(recovered_within(s.recovery_s, 2.0) for s in kidnapped)
            found = sum(recovered_within(s.relocalisation_s, 2.0) for s in kidnapped)
            out.append(
                f"\nKidnapping: {_KALMAN_LABEL[option]} recovered (its own accuracy) within 2 s "
                f"in {recovered} of {len(kidnapped)} TC3 runs, re-localised (the CSI's "
                f"accuracy) within 2 s in {found} of {len(kidnapped)}."
            )
        learnt = wheel_scale_line(records, option)
        if learnt:
            out.append("\n" + learnt)
    out += [
        "",
        "## Measured /locate latency",
        "",
        latency_table(records),
        "",
        "## Plots",
        "",
        "True path solid blue, raw estimates dashed, filtered estimates solid (per Kalman "
        "option); errors over time; latency per antenna count.",
        "",
    ]
    out += [f"![{p.stem}]({p.name})" for p in plots]
    return "\n".join(out) + "\n"


def write_report(records: Sequence[RunRecord], out_dir: Path, context: dict[str, Any]) -> Path:
    """Plots and ``report.md`` into ``out_dir``; returns the report's path."""
    out_dir.mkdir(parents=True, exist_ok=True)
    cases = _axes(records)[0]
    plots = [plot_cases(cases, out_dir)]
    plots += [plot_routes(records, c, out_dir) for c in cases]
    plots += [plot_errors(records, c, out_dir) for c in cases]
    plots.append(plot_latency(records, out_dir))
    path = out_dir / "report.md"
    path.write_text(markdown(records, context, plots))
    return path
