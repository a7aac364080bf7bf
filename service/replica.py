"""The folder the uvicorn workers of one replica share (``hynn serve --workers N``, N > 1).

``hynn serve`` makes a fresh private folder and names it in ``PROMETHEUS_MULTIPROC_DIR``, which
every worker inherits. prometheus_client keeps each process's counters there (its multiprocess
mode), and the workers keep there what they tell each other:

- ``reload.json``: the replica's reload generation and the versions its reload made current
  (the worker that answered ``POST /admin/models/reload`` writes it; the others follow it);
- ``worker-<pid>.json``: each worker's snapshot: the generation it follows, the versions it
  serves, whether it is ready, and its calibration windows (:mod:`service.observability`).

A file is written whole and renamed into place, so a reader never sees half of one; a worker
whose process is gone is skipped (and its files cleaned) by whoever reads next. The folder is
the replica's, not the fleet's: replicas are reloaded one by one (docs/deployment.md).
"""

from __future__ import annotations

import fcntl
import json
import os
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

#: prometheus_client's variable; ``hynn serve`` sets it when it starts several workers.
MULTIPROC_ENV = "PROMETHEUS_MULTIPROC_DIR"
_WORKER_FILE = re.compile(r"worker-(\d+)\.json")


def replica_folder() -> Path | None:
    """The replica's shared folder, or None for a server of one worker (or a test's app)."""
    path = os.environ.get(MULTIPROC_ENV)
    return Path(path) if path else None


@dataclass(frozen=True)
class Published:
    """A reload of the replica: its generation and each model's current ``id@version``."""

    generation: int
    current: tuple[str, ...]
    by: int  # the pid of the worker that answered the reload


class ReplicaFolder:
    """This worker's view of the replica's folder."""

    def __init__(self, path: Path, pid: int | None = None) -> None:
        self.path = path
        self.pid = pid or os.getpid()

    def published(self) -> Published | None:
        """The latest reload of the replica, None before the first."""
        raw = _read(self.path / "reload.json")
        if raw is None:
            return None
        return Published(int(raw["generation"]), tuple(raw["current"]), int(raw["by"]))

    def publish(self, current: list[str]) -> int:
        """Record a reload this worker made: the next generation (under a lock, so two reloads
        at once get two generations), which the other workers follow."""
        with (self.path / "reload.lock").open("a") as lock:
            fcntl.flock(lock, fcntl.LOCK_EX)
            before = self.published()
            generation = (before.generation if before else 0) + 1
            _write(
                self.path / "reload.json",
                {"generation": generation, "current": current, "by": self.pid},
            )
        return generation

    def write_snapshot(self, snapshot: dict[str, Any]) -> None:
        _write(self.path / f"worker-{self.pid}.json", {**snapshot, "pid": self.pid})

    def snapshots(self) -> dict[int, dict[str, Any]]:
        """Every live worker's latest snapshot, by pid (this one's as last written)."""
        out: dict[int, dict[str, Any]] = {}
        for path in self.path.glob("worker-*.json"):
            match = _WORKER_FILE.fullmatch(path.name)
            if match is None:
                continue
            pid = int(match.group(1))
            if not _alive(pid):
                self.forget(pid)
                continue
            raw = _read(path)
            if raw is not None:
                out[pid] = raw
        return out

    def forget(self, pid: int) -> None:
        """Drop a gone worker's snapshot and its live gauges (prometheus_client's files)."""
        from prometheus_client import multiprocess

        (self.path / f"worker-{pid}.json").unlink(missing_ok=True)
        multiprocess.mark_process_dead(pid, str(self.path))


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # someone else's process: alive
        return True
    return True


def _read(path: Path) -> dict[str, Any] | None:
    try:
        raw: dict[str, Any] = json.loads(path.read_bytes())
    except (FileNotFoundError, ValueError):
        return None
    return raw


def _write(path: Path, data: dict[str, Any]) -> None:
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(json.dumps(data))
    os.replace(tmp, path)
