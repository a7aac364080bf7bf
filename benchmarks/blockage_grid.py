"""The experiment grid's blockage events replayed offline: whether the tuned filter stays at or
below the raw error in every cell, and which re-localisations a blocked line of sight causes.

    .venv/bin/python benchmarks/blockage_grid.py --models models --store data/ula-20mm \\
        --out benchmarks/results/blockage_grid/SET/blockage.json

For each antenna count, case, noise level and blockage event the case's world has (a person
crossing between robot and array in every case, a cabinet in TC2), the frames are made as
``hynn simulate --blockage`` makes them (the same seeds: a frame nobody blocks is the unblocked
run's frame), the bundle's graph gives the fixes and the tuned filter replays them, CSI only and
with the wheel odometry (``replay_grid.replay``). Per cell: the raw and the filtered mean error,
the frames the blockage blocked, and the re-localisations outside TC3's kidnapping (those within
2 s after it are the kidnapping's), beside the unblocked run's, and how many were taken back.
``--tuning NAME=VALUE`` as in ``replay_grid.py``. ``--cabinet-models`` scores the cabinet's
cells with the bundles of a site furnished with it (``hynn data synth --furniture``).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

import numpy as np

from csi.noise import NOISE_LEVELS
from csi.paper import CASES
from loadtest.provenance import write_result
from simulator_client.csi_source import open_source
from simulator_client.experiment import ExperimentConfig, make_frames
from simulator_client.route import simulate
from simulator_client.world import load_case

sys.path.insert(0, str(Path(__file__).resolve().parent))
from replay_grid import (  # noqa: E402
    ANTENNAS,
    RECOVERY_LIMIT_S,
    Bundle,
    fix_covariances,
    parse_tuning,
    replay,
)


def _false_relocalisations(t_s: np.ndarray, reinitialised: np.ndarray, case: str) -> int:
    """Re-localisations but the kidnapping's (within 2 s after it)."""
    kidnap = load_case(case).kidnap_t_s
    mine = np.zeros(len(t_s), dtype=bool)
    if kidnap is not None:
        mine = (t_s >= kidnap) & (t_s <= kidnap + RECOVERY_LIMIT_S)
    return int(np.sum(reinitialised & ~mine))


def cells(args: argparse.Namespace, seed: int) -> list[dict[str, Any]]:
    """Every blocked cell of one seed, with its unblocked run's figures beside."""
    config, tunings = parse_tuning(args.tuning)
    setup = open_source("channel", args.store, "ULA", seed)
    cabinet_models = args.cabinet_models or args.models
    sets = {args.models, cabinet_models}
    r_m2 = {models: fix_covariances(models, tuple(args.antennas)) for models in sets}
    rows = []
    for n in args.antennas:
        bundles = {models: Bundle(models / f"ula-{n}") for models in r_m2}
        for case in CASES:
            route, events = simulate(case), sorted(load_case(case).blockage)
            for noise in args.noise:
                runs = {}
                for blockage in ("none", *events):
                    frames = make_frames(route, setup.source, ExperimentConfig(seed=seed), n,
                                         noise, setup.noise, blockage)  # fmt: skip
                    models = cabinet_models if blockage == "cabinet" else args.models
                    fx = bundles[models].fixes(frames)
                    for odometry in (False, True):
                        run = replay(fx, case, n, seed, r_m2[models][n], config, tunings, odometry)
                        errors = 1000.0 * np.linalg.norm(run.xy_m - fx.true_xy_m, axis=1)
                        raw = 1000.0 * np.linalg.norm(fx.raw_xy_m - fx.true_xy_m, axis=1)
                        false = _false_relocalisations(fx.t_s, run.reinitialised, case)
                        runs[blockage, odometry] = {
                            "raw_mm": float(raw.mean()),
                            "tuned_mm": float(errors.mean()),
                            "blocked_frames": int(np.sum(frames.blocked))
                            if frames.blocked is not None
                            else 0,
                            "frames": len(fx.t_s),
                            "false_relocalisations": false,
                            "taken_back": int(np.sum(run.reverted)),
                        }
                for (blockage, odometry), r in runs.items():
                    if blockage == "none":
                        continue
                    base = runs["none", odometry]
                    rows.append({
                        "seed": seed, "case": case, "blockage": blockage, "noise": noise,
                        "antennas": n, "odometry": odometry, **r,
                        "at_or_below_raw": r["tuned_mm"] <= r["raw_mm"],
                        "unblocked_false_relocalisations": base["false_relocalisations"],
                    })  # fmt: skip
    return rows


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--models", type=Path, default=Path("models"), help="bundles (ula-N/)")
    p.add_argument("--store", type=Path, default=Path("data/ula-20mm"))
    p.add_argument("--seeds", type=int, nargs="+", default=[0])
    p.add_argument("--antennas", type=int, nargs="+", choices=ANTENNAS, default=list(ANTENNAS))
    p.add_argument("--noise", nargs="+", choices=tuple(NOISE_LEVELS), default=list(NOISE_LEVELS))
    p.add_argument(
        "--cabinet-models",
        type=Path,
        help="bundles of the site with TC2's cabinet standing (a store made with hynn data "
        "synth --furniture): the cabinet's cells are scored with them, every other cell and "
        "the unblocked runs with --models",
    )
    p.add_argument("--tuning", nargs="*", default=[], metavar="NAME=VALUE")
    p.add_argument("--out", type=Path, help="the result file (JSON)")
    args = p.parse_args()
    rows = [row for seed in args.seeds for row in cells(args, seed)]
    for r in rows:
        if not r["at_or_below_raw"] or r["false_relocalisations"]:
            print(
                f"seed {r['seed']} {r['case']} {r['blockage']} {r['noise']} {r['antennas']} "
                f"antennas{' +odometry' if r['odometry'] else ''}: tuned {r['tuned_mm']:.1f} "
                f"vs raw {r['raw_mm']:.1f} mm, {r['false_relocalisations']} false "
                f"re-localisations ({r['unblocked_false_relocalisations']} unblocked), "
                f"{r['taken_back']} taken back"
            )
    ok = sum(r["at_or_below_raw"] for r in rows)
    caused = sum(r["false_relocalisations"] > r["unblocked_false_relocalisations"] for r in rows)
    print(f"tuned at or below raw in {ok} of {len(rows)} blocked cells; a false re-localisation "
          f"the unblocked run has not in {caused}")  # fmt: skip
    body = {"models": str(args.models), "seeds": args.seeds, "tuning": args.tuning}
    body |= {"cabinet_models": None if args.cabinet_models is None else str(args.cabinet_models)}
    body |= {"cells": len(rows), "at_or_below_raw": ok}
    write_result(args.out, {**body, "false_relocalisation_cells": caused, "rows": rows})
    return 0


if __name__ == "__main__":
    sys.exit(main())
