"""Whether each bundle states the error it makes: the mean NIS of its fixes on the experiment grid.

    .venv/bin/python benchmarks/grid_nis.py --models models --store data/ula-20mm \\
        --out benchmarks/results/grid_nis/SET/grid-nis.json
    .venv/bin/python benchmarks/grid_nis.py --replay-seeds 5 6 7 8 9 --cache results/fixes

It starts ``hynn serve`` on loopback, runs ``hynn simulate`` over it (the tuned filter, without
noise unless ``--noise`` says otherwise, with and without wheel odometry) and reads the service's
``hynn_fix_nis`` histogram per model from ``/metrics``: the normalised innovation squared of
every accepted fix that did not re-localise (its innovation against its stated covariance plus
the prediction's: docs/decisions/016-model-health-nis.md). A model whose stated
``position_std_mm`` holds, with errors independent from frame to frame, gives a mean of about 2
(the chi-square's with two degrees of freedom); the issue's band is [1.5, 3.0].

``--replay-seeds`` replays those seeds of the grid offline instead (``replay_grid.py``'s fixes
and filter: the service's figures, to the digit, for seed 0), and gives beside each mean the
share inside the 95 % ellipse and the mean the re-localisations would make.
"""

from __future__ import annotations

import argparse
import shlex
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

import httpx
from prometheus_client.parser import text_string_to_metric_families

from csi.noise import NOISE_LEVELS
from csi.options import add_antennas, add_choices
from loadtest.provenance import write_result
from service.tracking.fixes import CHI2_95
from simulator_client.local_server import local_service

sys.path.insert(0, str(Path(__file__).resolve().parent))  # replay_grid, for --replay-seeds

NIS_METRIC = "hynn_fix_nis"
#: The band a calibrated model's mean NIS lies in (issue 39).
BAND = (1.5, 3.0)


def nis_by_model(metrics_text: str) -> dict[str, dict[str, float]]:
    """Sum and count of the NIS histogram per model (over any other label), and their mean."""
    sums: dict[str, float] = {}
    counts: dict[str, float] = {}
    for family in text_string_to_metric_families(metrics_text):
        if family.name != NIS_METRIC:
            continue
        for sample in family.samples:
            model = sample.labels.get("model", "")
            if sample.name.endswith("_sum"):
                sums[model] = sums.get(model, 0.0) + sample.value
            elif sample.name.endswith("_count"):
                counts[model] = counts.get(model, 0.0) + sample.value
    return {
        m: {"fixes": counts[m], "mean_nis": sums.get(m, 0.0) / counts[m]}
        for m in sorted(counts)
        if counts[m] > 0
    }


def measure(args: argparse.Namespace, argv_out: list[str]) -> dict[str, Any]:
    with tempfile.TemporaryDirectory() as tmp, local_service(args.models) as (url, _pid):
        command = [sys.executable, "-m", "hynn", "simulate", "--url", url, "--store"]
        command += [str(args.store), "--seed", str(args.seed), "--kalman", "tuned"]
        command += ["--odometry", *args.odometry, "--noise", *args.noise]
        command += ["--antennas", *map(str, args.antennas), "--out", tmp]
        argv_out.append(shlex.join(["hynn", *command[3:-1], "DIR"]))
        print(f"$ {argv_out[-1]}", flush=True)
        subprocess.run(command, check=True, stdout=subprocess.DEVNULL)
        text = httpx.get(f"{url}/metrics", timeout=30).text
    models = nis_by_model(text)
    for figures in models.values():
        figures["in_band"] = BAND[0] <= figures["mean_nis"] <= BAND[1]
    return {"simulate": argv_out[-1], "band": list(BAND), "models": models}


def replayed(args: argparse.Namespace) -> dict[str, Any]:
    """The tuned filter over the grid's seeds ``--replay-seeds`` offline: per model, the NIS
    of its accepted fixes, and with its re-localisations; and of every fix, its error against
    its stated covariance (``e' R^-1 e``) and the lag-1 correlation of its normalised errors
    along each route and axis (least, mean, most)."""
    import numpy as np
    from replay_grid import cached_fixes, fix_covariances, parse_tuning, replay

    antennas = tuple(sorted(args.antennas))
    config, tunings = parse_tuning([])
    r_m2 = fix_covariances(args.models, antennas)
    health: dict[int, list[np.ndarray]] = {n: [] for n in antennas}
    every: dict[int, list[np.ndarray]] = {n: [] for n in antennas}
    truth: dict[int, list[np.ndarray]] = {n: [] for n in antennas}
    lag1: dict[int, list[float]] = {n: [] for n in antennas}
    for seed in args.replay_seeds:
        fixes = cached_fixes(args.models, args.store, seed, antennas, args.cache)
        for (case, noise, n), fx in fixes.items():
            if noise not in args.noise:
                continue
            e = fx.raw_xy_m - fx.true_xy_m
            solved = [np.linalg.solve(fx.fix_covariance_m2(i), v) for i, v in enumerate(e)]
            truth[n].append(np.einsum("ij,ij->i", e, np.array(solved)))
            z = e / fx.std_m
            lag1[n] += [float(np.corrcoef(z[:-1, a], z[1:, a])[0, 1]) for a in (0, 1)]
            for odometry in (o == "on" for o in args.odometry):
                run = replay(fx, case, n, seed, r_m2[n], config, tunings, odometry)
                health[n].append(run.fix_nis[~np.isnan(run.fix_nis)])
                every[n].append(run.mahalanobis2[~np.isnan(run.mahalanobis2)])
    models = {}
    for n in antennas:
        nis, all_nis = np.concatenate(health[n]), np.concatenate(every[n])
        models[f"ula-{n}"] = {
            "fixes": float(len(nis)),
            "mean_nis": float(nis.mean()),
            "inside_95": float(np.mean(nis <= CHI2_95)),
            "mean_with_relocalisations": float(all_nis.mean()),
            "relocalisations": float(len(all_nis) - len(nis)),
            "fix_nees_vs_truth": float(np.concatenate(truth[n]).mean()),
            "lag1_correlation": [min(lag1[n]), float(np.mean(lag1[n])), max(lag1[n])],
        }
    return {"replay_seeds": args.replay_seeds, "noise": args.noise, "models": models}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--models", type=Path, default=Path("models"), help="bundles to serve")
    p.add_argument("--store", type=Path, default=Path("data/ula-20mm"), help="the grid's store")
    p.add_argument("--seed", type=int, default=0, help="the grid's seed")
    add_antennas(p)
    add_choices(p, "--noise", tuple(NOISE_LEVELS), default=["none"], help="noise levels")
    add_choices(p, "--odometry", ("on", "off"), default=["on", "off"], help="wheel odometry")
    p.add_argument("--out", type=Path, help="the result file (JSON)")
    p.add_argument("--replay-seeds", type=int, nargs="+", help="replay these seeds offline")
    p.add_argument("--cache", type=Path, help="with --replay-seeds: keep the fixes here (.npz)")
    args = p.parse_args()
    if args.replay_seeds:
        body = replayed(args)
        body["band"] = list(BAND)
        for model, f in body["models"].items():
            f["in_band"] = BAND[0] <= f["mean_nis"] <= BAND[1]
            print(
                f"{model}: mean NIS {f['mean_nis']:.2f} over {f['fixes']:.0f} fixes, "
                f"{100 * f['inside_95']:.1f} % inside the 95 % ellipse; "
                f"{f['mean_with_relocalisations']:.2f} with its {f['relocalisations']:.0f} "
                f"re-localisations; the fixes against the truth {f['fix_nees_vs_truth']:.2f}, "
                "lag-1 correlation {:.2f} / {:.2f} / {:.2f}".format(*f["lag1_correlation"])
            )
        write_result(args.out, body)
        return 0
    simulate: list[str] = []
    try:
        body = measure(args, simulate)
    except subprocess.CalledProcessError as exc:
        print(f"grid_nis: hynn simulate failed (exit {exc.returncode})", file=sys.stderr)
        return 1
    for model, f in body["models"].items():
        verdict = "in" if f["in_band"] else "OUTSIDE"
        print(
            f"{model}: mean NIS {f['mean_nis']:.2f} over {f['fixes']:.0f} fixes ({verdict} {BAND})"
        )
    write_result(args.out, body)
    return 0


if __name__ == "__main__":
    sys.exit(main())
