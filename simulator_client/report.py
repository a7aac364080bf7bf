"""The experiment report: the paper's three tables in its layout, ours beside its, in Markdown.

The metrics are :mod:`simulator_client.scores`', the figures :mod:`simulator_client.report_plots`'.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any, Literal

import numpy as np

from csi import paper
from simulator_client.records import RunKey, RunRecord
from simulator_client.report_blockage import blockage_section
from simulator_client.report_plots import plot_cases, plot_errors, plot_latency, plot_routes
from simulator_client.robot import epuck2
from simulator_client.route import simulate
from simulator_client.scores import (
    KALMAN_LABEL,
    RECOVERY_FLOOR_MM,
    RECOVERY_HOLD,
    blockages,
    by_key,
    grid_axes,
    recovered_within,
    summarise,
    tuned_vs_raw,
)
from simulator_client.world import load_arena, load_case

_PAPER_KALMAN = {"off": False, "paper": True}  # which of the paper's rows each option matches


def _fmt(value: float | None, digits: int = 1) -> str:
    return "—" if value is None or not np.isfinite(value) else f"{value:.{digits}f}"


def _rows(records: Sequence[RunRecord], case: str) -> Iterator[tuple[list[str], str, str, str]]:
    """A table's rows: (first cells, blockage, noise, Kalman option); a blockage column only
    when the grid has blocked runs (rows "blocked" by a person or a cabinet)."""
    _, noises, _, kalman = grid_axes(records)
    present = {r.key.blockage for r in records if r.key.case == case}
    several = blockages(records) != ["none"]
    for b in (b for b in blockages(records) if b in present):
        for noise in noises:
            for k in kalman:
                first = [noise, KALMAN_LABEL[k]]
                yield ([_blocked_label(b), *first] if several else first), b, noise, k


def _blocked_label(blockage: str) -> str:
    return "none" if blockage == "none" else f"blocked: {blockage}"


def _head(records: Sequence[RunRecord], *columns: str) -> list[str]:
    several = blockages(records) != ["none"]
    return ["blockage"] * several + ["noise", "Kalman", *columns]


def mean_error_table(records: Sequence[RunRecord], case: str) -> str:
    """The paper's layout: noise x Kalman rows, antenna columns; ours beside the paper's (the
    paper had no blockage: its figures only in the unblocked rows)."""
    antennas = grid_axes(records)[2]
    idx = by_key(records)
    head = _head(records, *(f"{n} {who}" for n in antennas for who in ("ours", "paper")))
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for row, b, noise, k in _rows(records, case):
        for n in antennas:
            rec = idx.get(RunKey(case, noise, n, k, b))
            ours = summarise(rec).mean_mm if rec else None
            theirs = (
                paper.paper_mean_error(case, noise, _PAPER_KALMAN[k], n)
                if k in _PAPER_KALMAN and b == "none"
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
    antennas = grid_axes(records)[2]
    idx = by_key(records)
    head = _head(records, *(f"{n} antennas" for n in antennas))
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for row, b, noise, k in _rows(records, case):
        for n in antennas:
            rec = idx.get(RunKey(case, noise, n, k, b))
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


def latency_table(records: Sequence[RunRecord]) -> str:
    _, _, antennas, _ = grid_axes(records)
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
        f"Wheel scale learnt by {KALMAN_LABEL[option]} at the end of each of {len(final)} runs "
        f"(the simulator's: {true:.3f}, its {robot.wheel_radius_m * 1000:g} mm wheels over the "
        f"odometry's {robot.odometry.wheel_radius_m * 1000:g} mm; the filter starts at 1): "
        f"median {q[2]:.3f}, quartiles {q[1]:.3f}-{q[3]:.3f}, range {q[0]:.3f}-{q[4]:.3f}."
    )


def markdown(records: Sequence[RunRecord], context: dict[str, Any], plots: Sequence[Path]) -> str:
    """The whole report. ``context`` says where the frames and models came from."""
    cases = grid_axes(records)[0]
    out = _provenance(context) + _routes(records, cases) + _experiments(records, cases)
    out += blockage_section(records) + _targets(records)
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


def _provenance(context: dict[str, Any]) -> list[str]:
    """What is synthetic and what was measured, and where the frames and models came from."""
    robot, arena = epuck2(), load_arena()
    out = [
        "# HyNN-Locate: the paper's three experiments, re-run in our kinematic simulator",
        "",
        "## What is synthetic, what is measured",
        "",
        f"- **CSI**: {context.get('csi', 'unknown source')}",
        f"- **Models**: {context.get('models', 'the bundles loaded by the service')}",
        "- **Robot and routes**: our kinematic e-puck2 simulator (exact unicycle integration, "
        f"{arena.simulation_step_s:g} s step, ray-cast IR sensors, the paper's avoidance rule "
        "at the paper's turn rate but on an arc), not Webots: routes resemble the paper's but "
        "are not identical (lengths below). Its wheel odometry: stepper counts "
        f"({robot.odometry.steps_per_turn:,} steps per turn), the datasheet's "
        f"{robot.odometry.wheel_radius_m * 1000:g} mm wheel radius against the world's "
        f"{robot.wheel_radius_m * 1000:g} mm wheels, drifting slip.",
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
    ]
    return out


def _routes(records: Sequence[RunRecord], cases: Sequence[str]) -> list[str]:
    """Each case's route: its duration, frames, length beside the paper's, turns and contacts."""
    out = [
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
    return out


def _experiments(records: Sequence[RunRecord], cases: Sequence[str]) -> list[str]:
    """Per case: the mean error beside the paper's, its 90th percentile, the recovery times."""
    out: list[str] = []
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
    return out


def _targets(records: Sequence[RunRecord]) -> list[str]:
    """Where the tuned filters met their targets against the raw estimate, and the kidnapping."""
    out: list[str] = []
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
                f"\nKidnapping: {KALMAN_LABEL[option]} recovered (its own accuracy) within 2 s "
                f"in {recovered} of {len(kidnapped)} TC3 runs, re-localised (the CSI's "
                f"accuracy) within 2 s in {found} of {len(kidnapped)}."
            )
        learnt = wheel_scale_line(records, option)
        if learnt:
            out.append("\n" + learnt)
    return out


def write_report(records: Sequence[RunRecord], out_dir: Path, context: dict[str, Any]) -> Path:
    """Plots and ``report.md`` into ``out_dir``; returns the report's path."""
    out_dir.mkdir(parents=True, exist_ok=True)
    cases = grid_axes(records)[0]
    plots = [plot_cases(cases, out_dir)]
    plots += [plot_routes(records, c, out_dir) for c in cases]
    plots += [plot_errors(records, c, out_dir) for c in cases]
    plots.append(plot_latency(records, out_dir))
    path = out_dir / "report.md"
    path.write_text(markdown(records, context, plots))
    return path
