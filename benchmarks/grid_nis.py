"""Whether each bundle states the error it makes: the mean NIS of its fixes on the experiment grid.

    .venv/bin/python benchmarks/grid_nis.py --models models --store data/ula-20mm \\
        --out benchmarks/results/grid_nis/SET/grid-nis.json

It starts ``hynn serve`` on loopback, runs ``hynn simulate`` over it (the tuned filter, without
noise unless ``--noise`` says otherwise, with and without wheel odometry) and reads the service's
``hynn_fix_nis`` histogram per model from ``/metrics``: the normalised innovation squared of
every accepted fix (its innovation against its stated covariance plus the prediction's). A model
whose stated ``position_std_mm`` holds gives a mean of about 2 (the chi-square's with two degrees
of freedom); the issue's band is [1.5, 3.0].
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
from simulator_client.local_server import local_service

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


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--models", type=Path, default=Path("models"), help="bundles to serve")
    p.add_argument("--store", type=Path, default=Path("data/ula-20mm"), help="the grid's store")
    p.add_argument("--seed", type=int, default=0, help="the grid's seed")
    add_antennas(p)
    add_choices(p, "--noise", tuple(NOISE_LEVELS), default=["none"], help="noise levels")
    add_choices(p, "--odometry", ("on", "off"), default=["on", "off"], help="wheel odometry")
    p.add_argument("--out", type=Path, help="the result file (JSON)")
    args = p.parse_args()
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
