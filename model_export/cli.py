"""``hynn train``, ``add-noise-expert``, ``evaluate``, ``export``, ``adapt``, ``site-check``: the
options of each command (the handlers are :mod:`model_export.commands`).

Only argparse and the standard library at load time; torch is imported by the handlers.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from csi.options import SURVEY_ARRAY_HELP, add_antennas, add_array, add_choices
from csi.paper import NOISE_LEVELS
from model_export import commands
from model_export.defaults import (
    DEFAULT_AUGMENT,
    DEFAULT_BATCH_SIZE,
    DEFAULT_EPOCHS,
    DEFAULT_LEARNING_RATE,
    DEFAULT_LOSS,
    DEFAULT_NOISE_EXPERT,
    DEFAULT_PROFILE,
    DEFAULT_SCHEDULE,
    DEFAULT_THREADS,
    DEFAULT_WEIGHT_DECAY,
    LOSSES,
    PROFILE_NAMES,
    SCHEDULES,
)

_FMT = argparse.ArgumentDefaultsHelpFormatter
#: Kept in sync with model_export.train.data.SPLITS / evaluate.evaluation.METHODS (not imported:
#: torch).
_SPLITS = ("random", "spatial")
_METHODS = ("hynn", "knn", "mlp", "cnn", "likelihood")
#: The likelihood baseline runs when named: it measures the noise, not a localiser to serve.
_DEFAULT_METHODS = ("hynn", "knn", "mlp", "cnn")


def _training_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--data", type=Path, required=True, help="CSI store directory (hynn data ...)")
    _model_options(p)
    _fit_options(p)
    p.add_argument(
        "--augment",
        nargs="*",
        choices=list(NOISE_LEVELS),
        default=list(DEFAULT_AUGMENT),
        help="train the clean network with the paper's noise too: each row gets one of these "
        "levels (none: clean)",
    )


def _model_options(p: argparse.ArgumentParser) -> None:
    add_antennas(p, help="antenna counts (the paper's ULA subsets), one model each")
    p.add_argument(
        "--profile",
        choices=PROFILE_NAMES,
        default=DEFAULT_PROFILE,
        help="network: 'grid' = frame-normalised CSI, dense branch + CNN on the antenna x "
        "subcarrier grid; 'angle-delay' = CNN on the angle-delay map; 'grid-cartesian' = "
        "without the normalisation; 'grid-delay' = both branches on the frame's delay taps -8..8; "
        "'angle-taps' = the same with the CNN on the taps' DFT over the antennas; "
        "'paper' = the published HyNN (polar, TINTO), 'compact' = "
        "a narrower HyNN; 'tiny', 'grid-tiny' = smoke tests only",
    )
    p.add_argument("--seed", type=int, default=0, help="seed of the split, weights and batches")
    p.add_argument(
        "--layout",
        choices=("polar", "cartesian"),
        default="polar",
        help="feature layout: modulus/argument (the paper) or real/imaginary",
    )


def _fit_options(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--epochs",
        type=int,
        default=None,
        help="epochs of the schedule (default: by antenna count, "
        + ", ".join(f"{e} from {a}" for a, e in DEFAULT_EPOCHS)
        + ", the noise expert's the same); early stopping after a quarter of them "
        "(at least 10) without a better validation error",
    )
    p.add_argument("--device", default="auto", help="'auto' (GPU when present), 'cpu', 'cuda:0'")
    p.add_argument("--batch-size", type=int, default=DEFAULT_BATCH_SIZE, help="batch size")
    p.add_argument(
        "--lr",
        type=float,
        default=DEFAULT_LEARNING_RATE,
        help="AdamW learning rate (the one-cycle schedule's peak)",
    )
    p.add_argument(
        "--weight-decay",
        type=float,
        default=None,
        help="AdamW weight decay (default: by antenna count, "
        + ", ".join(f"{d:g} from {a}" for a, d in DEFAULT_WEIGHT_DECAY)
        + ")",
    )
    p.add_argument(
        "--schedule",
        choices=SCHEDULES,
        default=DEFAULT_SCHEDULE,
        help="learning-rate schedule: warm-up + cosine decay (one-cycle) or constant",
    )
    p.add_argument(
        "--loss",
        choices=LOSSES,
        default=DEFAULT_LOSS,
        help="training loss: the mean squared error of the scaled coordinates, or the mean "
        "Euclidean distance (the error reported)",
    )
    p.add_argument(
        "--noise-expert",
        nargs="*",
        choices=[level for level in NOISE_LEVELS if level != "none"],
        default=list(DEFAULT_NOISE_EXPERT),
        help="train a second network on these noise levels; the bundle's graph sends each "
        "frame to it or to the clean network by the frame's own delay spread (no levels: one "
        "network)",
    )
    p.add_argument(
        "--threads",
        type=int,
        default=DEFAULT_THREADS,
        help="CPU threads for training (0 = every core; hynn train shares them among its --jobs); "
        "on a CPU shared with other work, 1 can be several times faster "
        "(docs/decisions/003-training-defaults.md, 'Training cost')",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bars")


def register(subparsers: Any) -> None:
    for add in (
        _add_train,
        _add_noise_expert,
        _add_evaluate,
        _add_export,
        _add_adapt,
        _add_site_check,
    ):
        add(subparsers)


def _add_train(subparsers: Any) -> None:
    p = subparsers.add_parser(
        "train",
        help="train HyNN models and write one ONNX bundle per antenna count",
        description="Train the HyNN (MLP on the features + CNN on their TINTO image) for each "
        "antenna count, export model.onnx and model.int8.onnx with scaling and TINTO inside the "
        "graph, and write manifest.json (checksums, validation covariance, test metrics, "
        "provenance). Bundles go to OUT/<array>-<antennas>/.",
        formatter_class=_FMT,
    )
    _training_options(p)
    p.add_argument("--out", type=Path, default=Path("models"), help="directory of the bundles")
    p.add_argument(
        "--split",
        choices=_SPLITS,
        default="random",
        help="'random' 85/10/5 (the paper) or 'spatial' (whole 250 mm blocks held out)",
    )
    p.add_argument("--no-int8", action="store_true", help="skip the int8 variant")
    p.add_argument(
        "--jobs",
        type=int,
        default=0,
        help="bundles trained at once, one process each (0 = as many as the cores and the "
        "memory allow; 1 = one after the other in this process)",
    )
    p.set_defaults(func=commands.train)


def _add_noise_expert(subparsers: Any) -> None:
    p = subparsers.add_parser(
        "add-noise-expert",
        help="give bundles trained with one network their noise expert",
        description="Train the noise expert of each BUNDLE on the store, split, seed and "
        "layout it was trained on, and rewrite the bundle with both networks and the gate "
        "(its clean network is unchanged). Training options as for hynn train.",
        formatter_class=_FMT,
    )
    p.add_argument("bundles", type=Path, nargs="+", help="bundle directories (hynn train)")
    p.add_argument(
        "--data", type=Path, required=True, help="the CSI store the bundles were trained on"
    )
    _fit_options(p)
    p.add_argument("--no-int8", action="store_true", help="skip the int8 variant")
    # The seed is the bundle's; the clean network's augmentation is not retrained.
    p.set_defaults(func=commands.add_noise_expert, seed=0, augment=[])


def _add_evaluate(subparsers: Any) -> None:
    p = subparsers.add_parser(
        "evaluate",
        help="compare HyNN, k-NN, MLP-only and CNN-only; write a Markdown table and plots",
        description="Score every method on the test split of each split kind and antenna "
        "count. HyNN bundles in --models are reused when they were trained on the same store, "
        "split, seed and layout; anything else is trained here. Writes evaluation.md, "
        "evaluation.json, error CDF and error map PNGs.",
        formatter_class=_FMT,
    )
    _training_options(p)
    p.add_argument("--models", type=Path, default=Path("models"), help="bundles to reuse")
    p.add_argument("--out", type=Path, default=Path("results"), help="directory for the results")
    add_choices(p, "--splits", _SPLITS, help="split kinds")
    add_choices(
        p,
        "--methods",
        _METHODS,
        default=_DEFAULT_METHODS,
        help="methods to run ('likelihood': the Bayes estimate under the paper's noise model, "
        "told each test set's level; only when named)",
    )
    add_choices(
        p,
        "--noise",
        list(NOISE_LEVELS),
        default=["none"],
        help="test noise levels (the paper's model, csi.noise), each scored separately",
    )
    p.add_argument("--no-plots", action="store_true", help="skip the PNG plots")
    p.add_argument(
        "--clear-training",
        action="store_true",
        help="a store with people in it: train on (and reuse the bundles of) its clear rows "
        "alone, the store made without people, and score its blocked rows too",
    )
    p.set_defaults(func=commands.evaluate)


def _add_export(subparsers: Any) -> None:
    p = subparsers.add_parser(
        "export",
        help="re-export a bundle's ONNX graphs from its checkpoint and re-verify it",
        description="Rebuild model.onnx (and model.int8.onnx) from BUNDLE/checkpoint.pt, check "
        "ONNX Runtime against PyTorch on random inputs, and rewrite the manifest's checksums. "
        "With --out, writes a new bundle there and leaves BUNDLE untouched.",
        formatter_class=_FMT,
    )
    p.add_argument("bundle", type=Path, help="bundle directory written by hynn train")
    p.add_argument("--out", type=Path, default=None, help="write the bundle here instead")
    p.add_argument("--no-int8", action="store_true", help="skip the int8 variant")
    p.set_defaults(func=commands.export)


def _add_adapt(subparsers: Any) -> None:
    p = subparsers.add_parser(
        "adapt",
        help="fine-tune a bundle on a site survey, its synthetic store as the regulariser",
        description="Fine-tune BUNDLE's clean network on the survey's frames (a tidy CSV or a "
        "store of real frames at known positions) together with batches of the synthetic store "
        "it was trained on, refit its std head on the store's validation rows, and write the "
        "bundle to OUT/<name>/. Check it on survey rows it was not adapted on (hynn "
        "site-check, or hynn replay).",
        formatter_class=_FMT,
    )
    p.add_argument("bundle", type=Path, help="bundle directory written by hynn train")
    p.add_argument("--survey", type=Path, required=True, help="tidy CSV or store of the survey")
    p.add_argument(
        "--data", type=Path, required=True, help="the synthetic store the bundle was trained on"
    )
    p.add_argument("--out", type=Path, required=True, help="directory of the adapted bundle")
    p.add_argument(
        "--fit-rows",
        default=None,
        metavar="START:STOP",
        help="adapt on these survey rows only (0-based, STOP excluded)",
    )
    p.add_argument("--steps", type=int, default=300, help="fine-tuning steps")
    p.add_argument("--lr", type=float, default=2e-4, help="AdamW learning rate")
    p.add_argument(
        "--survey-weight",
        type=float,
        default=0.5,
        help="the survey's share of each step's loss (the rest: a batch of the store)",
    )
    p.add_argument(
        "--site-folds",
        type=int,
        default=2,
        help="contiguous blocks of the survey that cross-validate the adaptation and scale the "
        "bundle's stated error to the error it has on unseen survey points (0: keep the "
        "synthetic rows' calibration)",
    )
    p.add_argument("--seed", type=int, default=0, help="seed of the store batches")
    p.add_argument("--no-int8", action="store_true", help="skip the int8 variant")
    p.set_defaults(func=commands.adapt)


def _add_site_check(subparsers: Any) -> None:
    p = subparsers.add_parser(
        "site-check",
        help="measure bundles on a site survey: their error and 95 %%-ellipse share",
        description="Run each BUNDLE on the survey rows not fitted (all rows when every row is "
        "fitted): its error and the share of fixes inside their stated 95 % ellipse, flagged as "
        "a misfit below half. --fit-rows names the rows the calibration (hynn data calibrate) "
        "or adaptation (hynn adapt) was fitted on.",
        formatter_class=_FMT,
    )
    p.add_argument("bundles", type=Path, nargs="+", help="bundle directories (hynn train, adapt)")
    p.add_argument(
        "--survey",
        type=Path,
        required=True,
        help="tidy CSV (A1S1Mod, ..., PositionX, PositionY) or store of the survey",
    )
    add_array(p, help=SURVEY_ARRAY_HELP)
    p.add_argument(
        "--fit-rows",
        default=None,
        metavar="START:STOP",
        help="the survey rows fitted on (0-based, STOP excluded); the others are checked",
    )
    p.add_argument(
        "--record",
        action="store_true",
        help="record each bundle's check in its manifest (test_metrics.site_survey)",
    )
    p.set_defaults(func=commands.site_check)
