"""What each ``hynn`` command of :mod:`model_export.cli` does.

Only the standard library at load time (``hynn --help`` stays instant); each handler imports
torch and the rest of the package when it runs.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Any

from csi.paper import NOISE_LEVELS

if TYPE_CHECKING:
    from csi.geometry import ArrayName


def _fail(command: str, message: str) -> int:
    print(f"hynn {command}: error: {message}", file=sys.stderr)
    return 2


def _config(args: argparse.Namespace) -> Any:
    from model_export.train.config import TrainConfig, resolve_device

    resolve_device(args.device)
    return TrainConfig(
        epochs=args.epochs,
        batch_size=args.batch_size,
        learning_rate=args.lr,
        weight_decay=args.weight_decay,
        schedule=args.schedule,
        loss=args.loss,
        seed=args.seed,
        device=args.device,
        progress=not args.no_progress,
        threads=args.threads,
        augment=tuple(args.augment),
    )


def _store_and_config(args: argparse.Namespace) -> tuple[Any, Any]:
    """The store at ``--data`` and the training options (StoreError, ValueError if bad)."""
    from csi.store import CsiStore

    return CsiStore.open(args.data), _config(args)


def train(args: argparse.Namespace) -> int:
    from csi.store import StoreError

    try:
        store, config = _store_and_config(args)
    except (StoreError, ValueError) as exc:
        return _fail("train", str(exc))
    from model_export.parallel import (
        available_memory_bytes,
        plan_jobs,
        train_bundles,
        usable_cores,
    )
    from model_export.pipeline import train_bundle

    try:
        jobs = plan_jobs(
            args.antennas,
            len(store),
            cores=usable_cores(),
            memory_bytes=available_memory_bytes(),
            jobs=args.jobs,
        )
    except ValueError as exc:
        return _fail("train", str(exc))
    options = {
        "profile": args.profile,
        "split": args.split,
        "layout": args.layout,
        "int8": not args.no_int8,
        "noise_expert": tuple(args.noise_expert),
    }
    bundles: Iterator[Path]
    if jobs == 1:  # in this process, one after the other
        bundles = (
            train_bundle(store, n, args.out, config=config, **options) for n in args.antennas
        )
    else:
        print(f"hynn train: {len(args.antennas)} bundles, {jobs} at a time", flush=True)
        bundles = train_bundles(
            args.data, args.antennas, args.out, jobs=jobs, config=config, **options
        )
    try:
        for bundle in bundles:
            _print_bundle(bundle)
    except (StoreError, ValueError) as exc:
        return _fail("train", str(exc))
    return 0


def _print_bundle(bundle: Path) -> None:
    import json

    from csi.store import MANIFEST_FILE

    manifest = json.loads((bundle / MANIFEST_FILE).read_text())
    fp32 = manifest["test_metrics"]["fp32"]
    noise = manifest["test_metrics"]["noise"]
    by_level = " / ".join(f"{noise[level]['mean_error_mm']:.1f}" for level in NOISE_LEVELS)
    cover = manifest["test_metrics"]["uncertainty"]
    timings = manifest["training"]["timings_s"]
    print(
        f"{bundle}: test mean error {fp32['mean_error_mm']:.1f} mm "
        f"(median {fp32['median_error_mm']:.1f}, p95 {fp32['p95_error_mm']:.1f}; "
        f"{' / '.join(NOISE_LEVELS)} noise {by_level}); 1/2-sigma ellipses hold "
        f"{100 * cover['within_1_sigma']:.0f} / {100 * cover['within_2_sigma']:.0f} % "
        f"(39 / 86 expected); trained {manifest['training']['epochs_run']} epochs in "
        f"{timings['train']:.0f} s"
    )


def add_noise_expert(args: argparse.Namespace) -> int:
    from csi.bundle import BundleError
    from csi.store import StoreError

    try:
        store, config = _store_and_config(args)
    except (StoreError, ValueError) as exc:
        return _fail("add-noise-expert", str(exc))
    from model_export.pipeline import add_noise_expert

    for bundle in args.bundles:
        try:
            add_noise_expert(
                bundle, store, tuple(args.noise_expert), config=config, int8=not args.no_int8
            )
        except (StoreError, BundleError, FileNotFoundError, ValueError) as exc:
            return _fail("add-noise-expert", str(exc))
        _print_bundle(bundle)
    return 0


def evaluate(args: argparse.Namespace) -> int:
    from csi.bundle import BundleError
    from csi.store import StoreError

    try:
        store, config = _store_and_config(args)
    except (StoreError, ValueError) as exc:
        return _fail("evaluate", str(exc))
    from model_export.evaluate.evaluation import evaluate

    try:
        evaluate(
            store,
            args.antennas,
            args.out,
            splits=args.splits,
            methods=args.methods,
            profile=args.profile,
            models_dir=args.models if args.models.is_dir() else None,
            config=config,
            layout=args.layout,
            plots=not args.no_plots,
            noise_levels=args.noise,
            noise_expert=tuple(args.noise_expert),
            clear_training=args.clear_training,
        )
    except (StoreError, BundleError, ValueError) as exc:
        return _fail("evaluate", str(exc))
    print((args.out / "evaluation.md").read_text())
    print(f"wrote {args.out}/evaluation.md, evaluation.json and plots")
    return 0


def export(args: argparse.Namespace) -> int:
    from csi.bundle import BundleError
    from model_export.pipeline import reexport_bundle

    try:
        out = reexport_bundle(args.bundle, args.out, int8=not args.no_int8)
    except (BundleError, FileNotFoundError, ValueError) as exc:
        return _fail("export", str(exc))
    print(f"exported and verified {out}")
    return 0


def adapt(args: argparse.Namespace) -> int:
    import json

    from csi.bundle import BundleError
    from csi.store import CsiStore, StoreError

    try:
        survey, fit, _ = _survey_rows(args, "ULA")
        survey = survey.rows(fit)
        store = CsiStore.open(args.data)
    except (StoreError, ValueError) as exc:
        return _fail("adapt", str(exc))
    from model_export.adapt import adapt_bundle

    try:
        out = adapt_bundle(
            args.bundle,
            survey,
            store,
            args.out,
            steps=args.steps,
            learning_rate=args.lr,
            survey_weight=args.survey_weight,
            seed=args.seed,
            site_folds=args.site_folds,
            int8=not args.no_int8,
        )
    except (StoreError, BundleError, FileNotFoundError, ValueError) as exc:
        return _fail("adapt", str(exc))
    adapted = json.loads((out / "manifest.json").read_text())["training"]["adapted"]
    print(
        f"{out}: the {adapted['survey_frames']} survey frames err "
        f"{adapted['survey_error_mm_before']:.0f} mm before, "
        f"{adapted['survey_error_mm_after']:.0f} mm after {adapted['steps']} steps"
    )
    if site := adapted.get("site_cross_validation"):
        blocks = ", ".join(f"{e:.0f}" for e in site["block_error_mm"])
        print(
            f"cross-validated along the survey ({site['folds']} contiguous blocks): "
            f"{site['mean_error_mm']:.0f} mm ({blocks}); stated error scaled "
            f"{site['std_factor']:.2f} x to fit it"
        )
    _print_bundle(out)
    return 0


def _survey_rows(args: argparse.Namespace, array: ArrayName) -> tuple[Any, Any, Any]:
    """The survey at ``--survey``, its ``--fit-rows`` and the rest (StoreError, ValueError)."""
    import numpy as np

    from csi.calibration import Survey
    from csi.cli import row_range

    survey = Survey.read(args.survey, array)
    every = np.arange(len(survey.positions_mm))
    fit = every[row_range(args.fit_rows, len(every))]
    return survey, fit, np.setdiff1d(every, fit)


def site_check(args: argparse.Namespace) -> int:
    from csi.bundle import BundleError
    from csi.store import StoreError

    try:
        survey, fit, held_out = _survey_rows(args, args.array)
    except (StoreError, ValueError) as exc:
        return _fail("site-check", str(exc))
    from model_export.evaluate.site_check import check_site, format_check

    rows = held_out if len(held_out) else fit
    print(f"bundles on the {len(rows)} survey rows {'not fitted' if len(held_out) else 'fitted'}:")
    for bundle in args.bundles:
        try:
            result = check_site(bundle, survey.rows(rows), record=args.record)
        except (BundleError, ValueError) as exc:
            return _fail("site-check", f"{bundle}: {exc}")
        print(format_check(bundle, result))
    return 0
