"""``hynn simulate``, ``hynn replay``, ``hynn route`` and ``hynn models health``: their options
(argparse only at import time; what each does is in :mod:`simulator_client.commands` and
:mod:`simulator_client.health`)."""

from __future__ import annotations

import argparse
import os
from pathlib import Path

from csi.options import add_antennas, add_array, add_choices
from csi.paper import CASES, NOISE_LEVELS
from simulator_client.commands import replay_command, route_command, simulate_command
from simulator_client.grid_options import BLOCKAGES, GRID_KALMAN, KALMAN_CHOICES
from simulator_client.health import models_health_command

_HELP = argparse.ArgumentDefaultsHelpFormatter
_NOISE = tuple(NOISE_LEVELS)
_KALMAN = KALMAN_CHOICES


def _rate(value: str) -> str | float:
    if value in ("paper", "every"):
        return value
    try:
        rate = float(value)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"rate must be 'paper', 'every' or frames per second, got {value!r}"
        ) from None
    if not rate > 0:
        raise argparse.ArgumentTypeError(f"rate must be positive, got {value}")
    return rate


def _connection_arguments(p: argparse.ArgumentParser) -> None:
    """Where the service is, the API key it may want, and how long to wait for it."""
    p.add_argument("--url", default="http://127.0.0.1:8000", help="base URL of the service")
    key = p.add_mutually_exclusive_group()
    key.add_argument(
        "--api-key",
        default=os.environ.get("HYNN_API_KEY"),
        help="X-API-Key, when the service wants one (else HYNN_API_KEY; a flag shows in the "
        "process list: prefer the variable or --api-key-file)",
    )
    key.add_argument(
        "--api-key-file", type=Path, default=None, help="read the X-API-Key from this file"
    )
    p.add_argument("--timeout", type=float, default=30.0, help="HTTP timeout per request, s")


def _service_arguments(p: argparse.ArgumentParser) -> None:
    _connection_arguments(p)
    p.add_argument(
        "--encoding",
        choices=("binary", "json"),
        default="binary",
        help="/locate body: raw float32 features or JSON modulus+argument arrays",
    )
    p.add_argument(
        "--transport",
        choices=("http", "ws"),
        default="http",
        help="frames as one HTTP /locate request each, or over one WebSocket (/stream) per "
        "session (binary features either way with ws)",
    )
    add_array(p)
    p.add_argument(
        "--mcap",
        type=Path,
        default=None,
        metavar="FILE",
        help="also write the run(s) as an MCAP recording of ROS 2 messages (Foxglove)",
    )


def _source_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--csi",
        choices=("channel", "dataset"),
        default="channel",
        help="CSI along the route: the synthetic channel at the exact position (channel) or the "
        "mean of the nine nearest store positions, the paper's procedure (dataset)",
    )
    p.add_argument(
        "--store",
        type=Path,
        default=None,
        help="CSI store: the grid for --csi dataset, and the training data the noise's modulus "
        "range is fitted on (without it, channel frames over the four squares stand in)",
    )
    p.add_argument("--seed", type=int, default=0, help="seed of every random draw")


def register(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    _register_simulate(subparsers)
    _register_replay(subparsers)
    _register_route(subparsers)
    _register_models(subparsers)


def _register_simulate(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    sim = subparsers.add_parser(
        "simulate",
        help="run the paper's experiments in the kinematic simulator against the service",
        description="Drive the e-puck2 through the test cases, stream noisy CSI to the service, "
        "and write a CSV of every frame plus a Markdown report with plots.",
        formatter_class=_HELP,
    )
    _service_arguments(sim)
    _source_arguments(sim)
    _grid_arguments(sim)
    _filter_arguments(sim)
    sim.add_argument(
        "--pace",
        type=float,
        default=None,
        help="stream each run at this multiple of real time (1: as the robot drove), so that "
        "the live map (/ui) shows the robots moving; unset: as fast as the service answers",
    )
    sim.add_argument("--out", type=Path, default=Path("results"), help="output directory")
    sim.set_defaults(func=simulate_command)


def _grid_arguments(sim: argparse.ArgumentParser) -> None:
    """The experiment grid: cases x blockage x noise x antennas x Kalman option (x odometry),
    and rate."""
    add_choices(sim, "--cases", CASES, help="cases")
    add_choices(
        sim,
        "--blockage",
        BLOCKAGES,
        default=["none"],
        help="line-of-sight blockage events (--csi channel only): none, a person crossing "
        "between robot and array (every case), a cabinet outside the arena (TC2 only); each "
        "case runs those its world has",
    )
    add_choices(sim, "--noise", _NOISE, help="noise levels")
    add_antennas(sim, help="antenna counts (one bundle each on the service)")
    add_choices(
        sim,
        "--kalman",
        _KALMAN,
        default=list(GRID_KALMAN),
        help="Kalman options: off (raw), the paper's filter, our tuned filter, Monte Carlo "
        "localisation, the adaptive EKF (mcl and adaptive: not in the default grid)",
    )
    add_choices(
        sim,
        "--odometry",
        ("on", "off"),
        default=["off"],
        help="run the tuned filter without the robot's wheel odometry (off), with it, posted at "
        "every simulator step (on), or both (on off: adds the 'tuned + odometry' rows)",
    )
    sim.add_argument(
        "--rate",
        type=_rate,
        default="paper",
        help="frames/s: 'paper' (5/4/4/3 for 8/16/32/64 antennas), 'every' step, or a number",
    )


def _filter_arguments(sim: argparse.ArgumentParser) -> None:
    """The filters' start and the tuned filter's options (unset: the service's defaults)."""
    sim.add_argument(
        "--no-initial-pose",
        action="store_true",
        help="do not give the filters the true start pose (the paper's filter had it)",
    )
    sim.add_argument(
        "--process-noise",
        type=float,
        default=None,
        help="tuned filter's white-noise acceleration variance, (m/s^2)^2 (unset: the service's)",
    )
    sim.add_argument(
        "--gate-chi2",
        type=float,
        default=None,
        help="tuned filter's Mahalanobis gate, chi-square 2 dof (unset: the service's)",
    )
    sim.add_argument(
        "--initial-speed-std",
        type=float,
        default=0.1,
        help="the filters' speed std at the start pose, m/s (the e-puck2 cruises at 0.06 m/s)",
    )
    sim.add_argument(
        "--reinit-after",
        type=int,
        default=None,
        help="tuned filter re-initialises after this many rejections (unset: the service's)",
    )


def _register_replay(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    replay = subparsers.add_parser(
        "replay",
        help="stream the rows of a tidy CSV (A1S1Mod..., PositionX, PositionY) to the service",
        formatter_class=_HELP,
    )
    replay.add_argument("--csv", type=Path, required=True, help="tidy CSV, positions in mm")
    _service_arguments(replay)
    replay.add_argument("--kalman", choices=_KALMAN, default="tuned", help="Kalman option")
    replay.add_argument(
        "--rate",
        type=float,
        default=None,
        help="frames/s for the timestamps (default: the paper's rate for the antenna count)",
    )
    replay.add_argument("--out", type=Path, default=None, help="write every frame to this CSV")
    replay.set_defaults(func=replay_command)


def _register_route(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    route = subparsers.add_parser(
        "route",
        help="write a simulated route's frames as a tidy CSV (for hynn replay)",
        formatter_class=_HELP,
    )
    _source_arguments(route)
    route.add_argument("--case", choices=CASES, default="TC1", help="test case")
    add_antennas(route, several=False, help="antennas")
    route.add_argument("--noise", choices=_NOISE, default="none", help="noise level")
    route.add_argument("--rate", type=_rate, default="paper", help="frames/s, as for simulate")
    add_array(route)
    route.add_argument("--out", type=Path, required=True, help="CSV file to write")
    route.set_defaults(func=route_command)


def _register_models(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    models = subparsers.add_parser(
        "models",
        help="ask the service about its models: how their live fixes fit what they state",
        formatter_class=_HELP,
    )
    sub = models.add_subparsers(dest="models_command", metavar="ACTION", required=True)
    health = sub.add_parser(
        "health",
        help="each model version's live calibration beside its test figures, and a verdict",
        description="Per model version served (GET /models): the accepted fixes in the "
        "service's window, their mean NIS and share inside the 95 % ellipse, the bundle's "
        "test figures, and the service's verdict. Exit status 0 when no version drifts, 1 "
        "when one does, 2 when the service cannot be asked.",
        formatter_class=_HELP,
    )
    _connection_arguments(health)
    health.set_defaults(func=models_health_command)
