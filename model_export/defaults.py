"""The training defaults of ``hynn train``: one home, importable without numpy or torch.

They are the best configuration measured on the 20 mm store (see README.md, "Ablation");
``training.py``, ``pipeline.py``, ``cli.py`` and ``hynn demo`` all read them from here.
"""

from __future__ import annotations

#: Every network profile (``gridnet.GRID_PROFILES`` and ``hynn.PROFILES`` hold their widths).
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
DEFAULT_PROFILE = "grid-delay"
DEFAULT_EPOCHS = 60
DEFAULT_BATCH_SIZE = 128
#: Peak learning rate of the one-cycle schedule (the constant rate with ``--schedule constant``).
DEFAULT_LEARNING_RATE = 2e-3
DEFAULT_WEIGHT_DECAY = 1e-2
SCHEDULES = ("onecycle", "constant")
DEFAULT_SCHEDULE = "onecycle"
#: Training loss: ``euclidean`` = the mean distance (mm-proportional) between estimate and truth,
#: the very error reported; ``mse`` = the mean squared error of the scaled coordinates.
LOSSES = ("euclidean", "mse")
DEFAULT_LOSS = "euclidean"
#: Early stopping: epochs without a better validation mean error before training stops.
DEFAULT_PATIENCE = 10
#: CPU threads for torch; 0 = torch's default (every core).
DEFAULT_THREADS = 0
#: Noise levels (csi.noise.NOISE_LEVELS) drawn per training row as augmentation; () = none.
DEFAULT_AUGMENT: tuple[str, ...] = ()
#: Noise levels the noise expert of a bundle is trained on (its gate picks it per frame);
#: () = one network only.
DEFAULT_NOISE_EXPERT: tuple[str, ...] = ("low", "medium", "high")
