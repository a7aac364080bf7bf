"""The training defaults of ``hynn train``: one home, importable without numpy or torch.

They are the best configuration measured on the 20 mm store
(docs/decisions/003-training-defaults.md); ``train/config.py``, ``pipeline.py``, ``cli.py`` and
``hynn demo`` all read them from here.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TypeVar

T = TypeVar("T")

#: Every network profile (``nets.gridnet.GRID_PROFILES`` and ``nets.hynn.PROFILES`` hold their
#: widths).
PROFILE_NAMES = (
    "grid",
    "angle-delay",
    "grid-cartesian",
    "grid-delay",
    "angle-taps",
    "paper",
    "compact",
    "tiny",
    "grid-tiny",
)
DEFAULT_PROFILE = "angle-taps"
#: Epochs of the schedule by antenna count, of the clean network and of the noise expert:
#: ``(from_antennas, epochs)`` pairs, the last one at or below the count applies (``--epochs N``
#: sets one for all): as long as each count's network still gains, within the time the counts
#: take side by side; 32 antennas keep the fewest, since the process that trains 8, 16 and 32
#: antennas one after the other is the longer of the two (docs/decisions/003-training-defaults.md).
DEFAULT_EPOCHS: tuple[tuple[int, int], ...] = ((8, 150), (16, 90), (32, 60), (64, 90))
DEFAULT_BATCH_SIZE = 128
#: Peak learning rate of the one-cycle schedule (the constant rate with ``--schedule constant``).
DEFAULT_LEARNING_RATE = 2e-3
#: AdamW's weight decay by antenna count, ``(from_antennas, decay)`` pairs as for the epochs
#: (``--weight-decay D`` sets one for all). The 64-antenna network reads 12,800 inputs for
#: 13,500 training rows and overfits them without a stronger decay, which the smaller networks
#: do not need (docs/decisions/003-training-defaults.md).
DEFAULT_WEIGHT_DECAY: tuple[tuple[int, float], ...] = ((8, 1e-2), (64, 1e-1))
SCHEDULES = ("onecycle", "constant")
DEFAULT_SCHEDULE = "onecycle"
#: Training loss: ``mse`` = the mean squared error of the scaled coordinates; ``euclidean`` = the
#: mean distance between estimate and truth, the error reported. The distance gains on the
#: random split but loses on the spatial split, the int8 graphs and the odometry filter
#: (docs/decisions/003-training-defaults.md).
LOSSES = ("mse", "euclidean")
DEFAULT_LOSS = "mse"
#: Early stopping: epochs without a better validation mean error before training stops, at
#: least this many and a quarter of the schedule (the high-rate middle of a long one-cycle
#: schedule has stretches of ten epochs without a better validation error).
DEFAULT_PATIENCE = 10


def by_antenna_count(table: Sequence[tuple[int, T]], n_antennas: int) -> T:
    """The value of the last ``(from_antennas, value)`` pair at or below ``n_antennas`` (the
    first pair's for a count below them all)."""
    ordered = sorted(table, key=lambda pair: pair[0])
    values = [value for start, value in ordered if start <= n_antennas]
    return values[-1] if values else ordered[0][1]


def default_epochs(n_antennas: int) -> int:
    """The schedule's epochs for a network of ``n_antennas`` (:data:`DEFAULT_EPOCHS`)."""
    return by_antenna_count(DEFAULT_EPOCHS, n_antennas)


def default_weight_decay(n_antennas: int) -> float:
    """AdamW's weight decay for a network of ``n_antennas`` (:data:`DEFAULT_WEIGHT_DECAY`)."""
    return by_antenna_count(DEFAULT_WEIGHT_DECAY, n_antennas)


def default_patience(epochs: int) -> int:
    """Early stopping's patience for a schedule of ``epochs``."""
    return max(DEFAULT_PATIENCE, epochs // 4)


#: CPU threads for torch; 0 = torch's default (every core).
DEFAULT_THREADS = 0
#: Noise levels (csi.noise.NOISE_LEVELS) drawn per training row as augmentation; () = none.
DEFAULT_AUGMENT: tuple[str, ...] = ()
#: Noise levels the noise expert of a bundle is trained on (its gate picks it per frame);
#: () = one network only.
DEFAULT_NOISE_EXPERT: tuple[str, ...] = ("low", "medium", "high")
