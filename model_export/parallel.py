"""Training the bundles of several antenna counts at once, one process each.

A training step of these networks keeps two cores only partly busy: one-thread processes side
by side do more work between them than one process on every core
(docs/decisions/003-training-defaults.md). So ``hynn train`` runs one process
per antenna count, as many at once as the cores and the memory allow, each with its share of
the threads. A process holds its count's features in memory (the store's memory map is
shared), which is what bounds the jobs on a large store.
"""

from __future__ import annotations

import os
from collections.abc import Iterator, Sequence
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from dataclasses import replace
from multiprocessing import get_context
from pathlib import Path
from typing import Any

from csi.geometry import N_SUBCARRIERS
from model_export.train.config import TrainConfig

#: A training process's peak resident memory over its features' size (float32 rows x A x 200),
#: with a margin over the largest measured (docs/decisions/003-training-defaults.md).
MEMORY_PER_FEATURE_BYTE = 4.0
#: Share of the available memory the jobs running at once may plan to use.
MEMORY_SHARE = 0.8


def usable_cores() -> int:
    """The cores this process may run on (its affinity, as a container's CPU set gives it)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not Linux
        return max(1, os.cpu_count() or 1)


def available_memory_bytes() -> int | None:
    """MemAvailable of /proc/meminfo (what can be used without swapping), None if unknown."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return None


def job_memory_bytes(rows: int, n_antennas: int) -> float:
    """The planned peak memory of training one bundle of ``n_antennas`` on ``rows`` rows."""
    return MEMORY_PER_FEATURE_BYTE * rows * n_antennas * N_SUBCARRIERS * 2 * 4


def plan_jobs(
    counts: Sequence[int],
    rows: int,
    *,
    cores: int,
    memory_bytes: int | None,
    jobs: int = 0,
) -> int:
    """How many bundles to train at once: ``jobs`` if given (at most one per count), else as
    many as there are cores and counts while the largest of them fit in
    :data:`MEMORY_SHARE` of ``memory_bytes`` (one when the memory is unknown)."""
    if jobs < 0:
        raise ValueError(f"--jobs must be >= 0, got {jobs}")
    if jobs:
        return max(1, min(jobs, len(counts)))
    if memory_bytes is None:
        return 1
    need = sorted((job_memory_bytes(rows, n) for n in counts), reverse=True)
    planned = 1
    for j in range(2, min(cores, len(counts)) + 1):
        if sum(need[:j]) <= MEMORY_SHARE * memory_bytes:
            planned = j
    return planned


#: The progress bars' line of this worker process (set by :func:`_start_worker`).
_worker_line = 0


def _start_worker(lines: Any, lock: Any) -> None:
    """A worker takes a free line for its progress bars, and the lock they share."""
    from tqdm.auto import tqdm

    global _worker_line
    _worker_line = lines.get()
    tqdm.set_lock(lock)


def _train_one(
    store_path: Path, n_antennas: int, out_dir: Path, config: TrainConfig, options: dict[str, Any]
) -> Path:
    """A worker's job: open the store (a memory map, not pickled) and train one bundle."""
    from csi.store import CsiStore
    from model_export.pipeline import train_bundle

    config = replace(config, progress_position=_worker_line)
    return train_bundle(CsiStore.open(store_path), n_antennas, out_dir, config=config, **options)


def train_bundles(
    store_path: Path,
    counts: Sequence[int],
    out_dir: Path,
    *,
    jobs: int,
    config: TrainConfig,
    **options: Any,
) -> Iterator[Path]:
    """Train one bundle per antenna count with ``jobs`` processes, yielding each bundle as it
    is written; the largest counts start first, so the longest job does not start last.

    ``config``: with ``threads`` 0, each process gets an equal share of the usable cores.
    ``options`` go to :func:`~model_export.pipeline.train_bundle`. A job that fails cancels
    those not started and raises its error once the running ones have finished.
    """
    threads = config.threads or max(1, usable_cores() // jobs)
    order = sorted(counts, reverse=True)
    context = get_context("spawn")  # a fork would copy torch's threads and the parent's memory
    lines = context.Queue()
    for line in range(jobs):
        lines.put(line)
    job_config = replace(config, threads=threads)
    with ProcessPoolExecutor(
        max_workers=jobs,
        mp_context=context,
        initializer=_start_worker,
        initargs=(lines, context.RLock()),
    ) as pool:
        pending = {
            pool.submit(_train_one, store_path, n, out_dir, job_config, options) for n in order
        }
        while pending:
            done, pending = wait(pending, return_when=FIRST_COMPLETED)
            for future in done:
                if future.exception() is not None:
                    for other in pending:
                        other.cancel()
                yield future.result()
