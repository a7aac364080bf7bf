"""What a measurement ran, when, from which commit and on which machine: the block every result
file carries, so that a table rendered from it (``benchmarks/tables.py``) can say so."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]


def load_average() -> list[float]:
    """The machine's 1, 5 and 15 minute load averages: how busy it was besides the measurement."""
    return [round(v, 2) for v in os.getloadavg()]


#: The load average when the measuring process imported this module, which every benchmark does
#: before it measures: the start of the run, without each script having to record it.
LOAD_AT_START = load_average()


def _git(*args: str) -> str:
    return subprocess.run(["git", *args], cwd=ROOT, capture_output=True, text=True).stdout


def machine() -> dict[str, Any]:
    """Cores, CPU model and memory of this machine, from ``/proc``."""
    cpuinfo = Path("/proc/cpuinfo").read_text().splitlines()
    model = next((ln.split(":", 1)[1].strip() for ln in cpuinfo if ln.startswith("model name")), "")
    meminfo = Path("/proc/meminfo").read_text().splitlines()
    mem_kb = next(int(ln.split()[1]) for ln in meminfo if ln.startswith("MemTotal"))
    return {"nproc": os.cpu_count(), "cpu": model, "mem_gib": round(mem_kb / 2**20, 1)}


def provenance(argv: list[str], load_at_start: list[float] | None = None) -> dict[str, Any]:
    """The command (``argv`` run by this interpreter), the UTC date, the commit of this
    checkout and whether it had uncommitted changes, :func:`machine`, and the load average at
    the run's start (``load_at_start``, else :data:`LOAD_AT_START`) and now, at its end."""
    return {
        "command": [sys.executable, *argv],
        "date_utc": datetime.now(UTC).isoformat(timespec="seconds"),
        "git_commit": _git("rev-parse", "HEAD").strip(),
        "git_dirty": bool(_git("status", "--porcelain").strip()),
        "machine": machine(),
        "load_average": {
            "start": load_at_start or LOAD_AT_START,
            "end": load_average(),
        },
    }


def write_result(path: Path | None, body: dict[str, Any], argv: list[str] | None = None) -> None:
    """Write ``body`` with the :func:`provenance` block of ``argv`` (default ``sys.argv``) as
    JSON to ``path`` (nothing when it is ``None``): a result file ``benchmarks/tables.py``
    renders."""
    if path is None:
        return
    report = {"provenance": provenance(sys.argv if argv is None else argv), **body}
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(report, indent=2) + "\n")
    print(f"wrote {path}", file=sys.stderr)
