"""What a measurement ran, when, from which commit and on which machine: the block every result
file carries, so that a table rendered from it (``benchmarks/tables.py``) can say so."""

from __future__ import annotations

import os
import subprocess
import sys
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]


def _git(*args: str) -> str:
    return subprocess.run(["git", *args], cwd=ROOT, capture_output=True, text=True).stdout


def machine() -> dict[str, Any]:
    """Cores, CPU model and memory of this machine, from ``/proc``."""
    cpuinfo = Path("/proc/cpuinfo").read_text().splitlines()
    model = next((ln.split(":", 1)[1].strip() for ln in cpuinfo if ln.startswith("model name")), "")
    meminfo = Path("/proc/meminfo").read_text().splitlines()
    mem_kb = next(int(ln.split()[1]) for ln in meminfo if ln.startswith("MemTotal"))
    return {"nproc": os.cpu_count(), "cpu": model, "mem_gib": round(mem_kb / 2**20, 1)}


def provenance(argv: list[str]) -> dict[str, Any]:
    """The command (``argv`` run by this interpreter), the UTC date, the commit of this
    checkout and whether it had uncommitted changes, and :func:`machine`."""
    return {
        "command": [sys.executable, *argv],
        "date_utc": datetime.now(UTC).isoformat(timespec="seconds"),
        "git_commit": _git("rev-parse", "HEAD").strip(),
        "git_dirty": bool(_git("status", "--porcelain").strip()),
        "machine": machine(),
    }
