"""``hynn data ...``: make, import, export and inspect CSI stores.

Only argparse is imported at load time; each handler imports what it needs.
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import replace
from pathlib import Path
from typing import Any

from csi.options import SURVEY_ARRAY_HELP, add_antennas, add_array

_FMT = argparse.ArgumentDefaultsHelpFormatter


def register(subparsers: Any) -> None:
    data = subparsers.add_parser(
        "data",
        help="make, import, export and inspect CSI stores",
        description="Make, import, export and inspect CSI stores (the dataset layer).",
        formatter_class=_FMT,
    )
    sub = data.add_subparsers(dest="data_command", metavar="ACTION", required=True)
    _add_synth(sub)
    _add_calibrate(sub)
    _add_stats(sub)
    _add_import_kuleuven(sub)
    _add_export_csv(sub)
    _add_import_csv(sub)
    _add_info(sub)


def _add_synth(sub: Any) -> None:
    p = sub.add_parser(
        "synth",
        help="synthesise a store on a grid over the four squares",
        description="Synthesise physically modelled CSI (KU Leuven frame, units and layout) on a "
        "regular grid over the dataset's four 1.25 m squares. Resumes an interrupted run.",
        formatter_class=_FMT,
    )
    p.add_argument("--out", type=Path, required=True, help="store directory to create")
    p.add_argument(
        "--grid-mm",
        type=float,
        default=20.0,
        help="grid pitch in mm (5 reproduces the dataset's 252,004 positions)",
    )
    p.add_argument(
        "--area",
        type=float,
        nargs=4,
        default=None,
        metavar=("X_MIN", "X_MAX", "Y_MIN", "Y_MAX"),
        help="keep the grid positions inside this box (mm): the part of the site the robots "
        "drive (default: all four squares)",
    )
    add_array(p, help="array layout")
    p.add_argument("--seed", type=int, default=0, help="seed of the measurement noise")
    p.add_argument("--snr-db", type=float, default=25.0, help="SNR of the AWGN (mean power)")
    p.add_argument("--no-quantise", action="store_true", help="skip the 1/256 quantisation")
    p.add_argument("--chunk", type=int, default=1024, help="positions generated per chunk")
    p.add_argument(
        "--channel",
        type=Path,
        default=None,
        help="a calibrated site channel (hynn data calibrate) instead of the generator's own "
        "site; its array is used, and --snr-db / --no-quantise still apply",
    )
    p.add_argument(
        "--blockage-share",
        type=float,
        default=0.0,
        help="share of the positions that get a second row with a person standing in their "
        "line of sight (0 to 1): a bundle trained on the store learns from blocked frames too, "
        "and reports them apart",
    )
    p.add_argument(
        "--furniture",
        type=float,
        nargs=4,
        action="append",
        default=[],
        metavar=("X_M", "Y_M", "WIDTH_M", "HEIGHT_M"),
        help="a blocker that stands in the room for good (a cabinet: a screen on the floor at "
        "x, y in the dataset's frame, m), repeatable: every row is made with it in place, so a "
        "bundle trained on the store knows the site as it is furnished",
    )
    p.add_argument("--overwrite", action="store_true", help="replace an existing store")
    p.set_defaults(func=_synth)


def _add_calibrate(sub: Any) -> None:
    p = sub.add_parser(
        "calibrate",
        help="fit the channel model to a site from a survey (real frames at known positions)",
        description="Fit the generator's site parameters to a survey: per-element complex gains "
        "(and with them the amplitude scale), the common delay, the user antenna's height and "
        "how much of the generator's room to keep (chosen by contiguous cross-validation along "
        "the survey). Prints the fit per element and per subcarrier, on the survey and on "
        "held-out contiguous blocks, and writes the calibrated channel for hynn data synth "
        "--channel (hynn site-check then measures bundles on the survey rows not fitted).",
        formatter_class=_FMT,
    )
    p.add_argument(
        "survey", type=Path, help="tidy CSV (A1S1Mod, ..., PositionX, PositionY) or store"
    )
    p.add_argument(
        "--out", type=Path, required=True, help="calibrated channel file to write (JSON)"
    )
    add_array(p, help=SURVEY_ARRAY_HELP)
    p.add_argument(
        "--fit-rows",
        default=None,
        metavar="START:STOP",
        help="fit on these survey rows only (0-based, STOP excluded), keeping the rest to test on",
    )
    p.add_argument("--folds", type=int, default=4, help="contiguous blocks of the cross-validation")
    p.add_argument(
        "--room-scale",
        type=float,
        default=None,
        help="keep the generator's room (reflections and scatterers) at this scale instead of "
        "the one cross-validation picks (1: the generator's whole room, 0: line of sight only)",
    )
    p.set_defaults(func=_calibrate)


def _add_stats(sub: Any) -> None:
    p = sub.add_parser(
        "stats",
        help="print the realism statistics of a store beside the real data's",
        description="Modulus statistics (all 64 and the 8 central antennas), strongest/weakest "
        "antenna ratio, band-edge ratio and spatial correlation at 5/10/20/50 mm along +y, "
        "measured on the dataset's first track (x = -1437 mm, y from 1155 mm), beside the "
        "figures of the real ULA data.",
        formatter_class=_FMT,
    )
    p.add_argument("store", type=Path, help="store directory")
    p.add_argument(
        "--real",
        type=Path,
        default=None,
        help="a real KU Leuven scenario folder (samples/...) to measure as well",
    )
    p.set_defaults(func=_stats)


def _add_import_kuleuven(sub: Any) -> None:
    p = sub.add_parser(
        "import-kuleuven",
        help="stream a KU Leuven scenario folder into a store",
        description="Import <SCEN>_lab_LoS/{antenna_positions.npy, user_positions.npy, "
        "samples/channel_measurement_NNNNNN.npy} into one compact store. Re-running the same "
        "command after an interruption resumes where it stopped.",
        formatter_class=_FMT,
    )
    p.add_argument("scenario", type=Path, help="scenario folder, e.g. ULA_lab_LoS")
    p.add_argument("--out", type=Path, required=True, help="store directory to create")
    p.add_argument("--limit", type=int, default=None, help="import only the first N positions")
    p.add_argument("--overwrite", action="store_true", help="replace an existing store")
    p.set_defaults(func=_import_kuleuven)


def _add_export_csv(sub: Any) -> None:
    p = sub.add_parser(
        "export-csv",
        help="write a store as the paper's tidy CSV",
        description="Write A1S1Mod, A1S1Arg, ..., PositionX, PositionY for the paper's antenna "
        "subset (modulus, argument in radians, positions in mm).",
        formatter_class=_FMT,
    )
    p.add_argument("store", type=Path, help="store directory")
    add_antennas(p, several=False, help="the paper's antenna subset")
    p.add_argument("--out", type=Path, required=True, help="CSV file to write")
    p.set_defaults(func=_export_csv)


def _add_import_csv(sub: Any) -> None:
    p = sub.add_parser(
        "import-csv",
        help="read the paper's tidy CSV into a store",
        description="Read a tidy CSV (A1S1Mod, ..., PositionX, PositionY) into a store holding the "
        "paper's subset of that many antennas.",
        formatter_class=_FMT,
    )
    p.add_argument("csv", type=Path, help="tidy CSV file")
    p.add_argument("--out", type=Path, required=True, help="store directory to create")
    add_array(p, help="array whose paper subset the A1..An columns are")
    p.add_argument("--overwrite", action="store_true", help="replace an existing store")
    p.set_defaults(func=_import_csv)


def _add_info(sub: Any) -> None:
    p = sub.add_parser("info", help="print a store's manifest", formatter_class=_FMT)
    p.add_argument("store", type=Path, help="store directory")
    p.add_argument("--verify", action="store_true", help="recompute and check the checksums")
    p.set_defaults(func=_info)


def _fail(message: str) -> int:
    print(f"hynn data: error: {message}", file=sys.stderr)
    return 2


def _bar(total: int, unit: str = "pos", desc: str = "") -> Any:
    from tqdm import tqdm

    return tqdm(total=total, unit=unit, desc=desc, dynamic_ncols=True)


def _synth(args: argparse.Namespace) -> int:
    from csi.channel import ChannelParams
    from csi.geometry import grid_positions_mm, in_area
    from csi.store import StoreError
    from csi.synthesis import blocked_twins, synthesise_store

    try:
        grid = grid_positions_mm(args.grid_mm)
        n = len(grid) if args.area is None else int(in_area(grid, tuple(args.area)).sum())
        if args.blockage_share:
            n += len(blocked_twins(n, args.blockage_share, args.seed))
        params = ChannelParams()
        if args.channel is not None:
            from csi.calibration import read_channel

            args.array, params = read_channel(args.channel)
        params = replace(params, snr_db=args.snr_db, quantise=not args.no_quantise)
        if args.furniture:
            params = replace(params, blockers=(*params.blockers, *map(tuple, args.furniture)))
        with _bar(n, desc="synthesising") as bar:
            store = synthesise_store(
                args.out,
                pitch_mm=args.grid_mm,
                area_mm=None if args.area is None else tuple(args.area),
                array=args.array,
                params=params,
                seed=args.seed,
                chunk=args.chunk,
                overwrite=args.overwrite,
                progress=bar.update,
                blockage_share=args.blockage_share,
            )
    except (StoreError, ValueError) as exc:
        return _fail(str(exc))
    size_gb = store.csi.nbytes / 1e9
    print(
        f"wrote {len(store)} positions x 64 antennas x 100 subcarriers ({size_gb:.2f} GB) "
        f"to {store.path}"
    )
    return 0


def row_range(text: str | None, n: int) -> slice:
    """``START:STOP`` (either may be empty) as a slice of ``n`` rows; ValueError if bad."""
    if text is None:
        return slice(0, n)
    try:
        start, stop = (int(v) if v else None for v in text.split(":"))
    except ValueError:
        raise ValueError(f"--fit-rows must be START:STOP, got {text!r}") from None
    rows = slice(start, stop)
    if len(range(*rows.indices(n))) < 2:
        raise ValueError(f"--fit-rows {text} selects fewer than two of the {n} survey rows")
    return rows


def _calibrate(args: argparse.Namespace) -> int:
    import numpy as np

    from csi.calibration import ROOM_SCALES, Survey, calibrate, format_report
    from csi.store import StoreError

    try:
        survey = Survey.read(args.survey, args.array)
        n = len(survey.positions_mm)
        fit = np.arange(n)[row_range(args.fit_rows, n)]
        scales = ROOM_SCALES if args.room_scale is None else (args.room_scale,)
        cal = calibrate(survey.rows(fit), folds=args.folds, room_scales=scales)
    except (StoreError, ValueError) as exc:
        return _fail(str(exc))
    print(format_report(cal.report))
    cal.write(args.out)
    print(f"wrote the calibrated channel to {args.out} (hynn data synth --channel {args.out})")
    print(_area_hint(survey.positions_mm[:, :2], args.out))
    return 0


def _area_hint(xy_mm: Any, channel: Path) -> str:
    """Which of the dataset's squares holds the survey: the ``--area`` of the site's store."""
    from csi.geometry import SQUARES_MM, in_area

    for (x0, x1), (y0, y1) in SQUARES_MM:
        if in_area(xy_mm, (x0, x1, y0, y1)).all():
            return (
                f"the survey lies in the dataset's square x {x0:g}..{x1:g}, y {y0:g}..{y1:g} mm: "
                f"hynn data synth --channel {channel} --area {x0:g} {x1:g} {y0:g} {y1:g} "
                "makes a store of it (if the robots drive there)"
            )
    lo, hi = xy_mm.min(axis=0), xy_mm.max(axis=0)
    return (
        f"the survey spans x {lo[0]:.0f}..{hi[0]:.0f}, y {lo[1]:.0f}..{hi[1]:.0f} mm; "
        "hynn data synth --area X_MIN X_MAX Y_MIN Y_MAX keeps a store to where the robots drive"
    )


def _stats(args: argparse.Namespace) -> int:
    from csi.stats import real_samples_report, store_report
    from csi.store import CsiStore, StoreError

    try:
        print(store_report(CsiStore.open(args.store)))
        if args.real is not None:
            print()
            print(real_samples_report(args.real))
    except (StoreError, ValueError) as exc:
        return _fail(str(exc))
    return 0


def _import_kuleuven(args: argparse.Namespace) -> int:
    from csi.kuleuven import Scenario, import_scenario
    from csi.store import StoreError

    try:
        n = len(Scenario.open(args.scenario).user_positions_mm)
        n = n if args.limit is None else min(n, args.limit)
        with _bar(n, desc="importing") as bar:
            store = import_scenario(
                args.scenario,
                args.out,
                limit=args.limit,
                overwrite=args.overwrite,
                progress=bar.update,
            )
    except StoreError as exc:
        return _fail(str(exc))
    print(f"imported {len(store)} positions ({store.array}) into {store.path}")
    return 0


def _export_csv(args: argparse.Namespace) -> int:
    from csi.store import CsiStore, StoreError
    from csi.tidy import write_tidy_csv

    try:
        store = CsiStore.open(args.store)
        store.columns_for(args.antennas)
        with _bar(len(store), unit="row", desc="writing CSV") as bar:
            write_tidy_csv(args.out, store, args.antennas, progress=bar.update)
    except StoreError as exc:
        return _fail(str(exc))
    print(f"wrote {len(store)} rows x {args.antennas} antennas to {args.out}")
    return 0


def _import_csv(args: argparse.Namespace) -> int:
    from csi.store import StoreError
    from csi.tidy import import_tidy_csv

    try:
        store = import_tidy_csv(args.csv, args.out, array=args.array, overwrite=args.overwrite)
    except (StoreError, ValueError) as exc:
        return _fail(str(exc))
    print(f"imported {len(store)} rows x {len(store.antenna_indices)} antennas into {store.path}")
    return 0


def _info(args: argparse.Namespace) -> int:
    import json

    from csi.store import CsiStore, StoreError

    try:
        store = CsiStore.open(args.store)
        if args.verify:
            store.verify()
    except StoreError as exc:
        return _fail(str(exc))
    print(json.dumps(store.manifest, indent=2))
    if args.verify:
        print("checksums OK")
    return 0
