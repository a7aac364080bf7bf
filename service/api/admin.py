"""Operators' routes, behind the admin keys (``HYNN_ADMIN_KEYS``; none: 403): loading new model
versions without a restart (docs/decisions/005-model-versions.md), in every worker of a replica.

A reload reaches one worker. In a replica of several workers (:mod:`service.replica`) that worker
then records the reload's generation and the versions it made current, and every other worker,
looking every :data:`FOLLOW_INTERVAL_S`, rescans the folder and makes those versions current
too; the answer waits (at most :data:`FOLLOW_TIMEOUT_S`) until every live worker has. A worker
that cannot serve a version the reload made current (its copy failed a check that passed in the
answering worker) stops serving: not ready (``/readyz`` and ``/locate`` 503, naming the version)
rather than serving another version as current, and it tries again every
:data:`RETRY_INTERVAL_S` until a reload repairs it; the answer is then a 422 that names it.
"""

from __future__ import annotations

import asyncio
import logging
import math
import time
from typing import Any, Literal

from fastapi import APIRouter
from fastapi.responses import JSONResponse
from pydantic import BaseModel, Field

from service.api.deps import Admin, AppState, State
from service.api.schemas import Problem
from service.replica import ReplicaFolder

log = logging.getLogger("service.api.admin")
router = APIRouter()

#: How often a worker of a replica looks for the others' reloads, s.
FOLLOW_INTERVAL_S = 0.5
#: The longest a reload's answer waits for the replica's other workers to follow it, s.
FOLLOW_TIMEOUT_S = 20.0
#: How often a worker that could not follow a reload tries again, s.
RETRY_INTERVAL_S = 5.0


class BundleReload(BaseModel):
    """What a reload did with one bundle folder of the models folder."""

    bundle: str = Field(description="The folder's name.")
    model_id: str | None = Field(description="Its model id (null: its manifest is unreadable).")
    version: str | None
    outcome: Literal["loaded", "current", "unchanged", "failed"] = Field(
        description="'loaded': verified and now current; 'current': a version still loaded made "
        "current again (a rollback); 'unchanged': already current; 'failed': refused, nothing "
        "changed for it (see detail)."
    )
    detail: str | None = Field(default=None, description="Why it failed.")


class WorkerState(BaseModel):
    """One uvicorn worker of the replica after the reload."""

    pid: int
    generation: int = Field(description="The replica's latest reload it has followed.")
    current: list[str] = Field(description="Each model's current 'id@version' in it.")
    ready: bool
    detail: str | None = Field(default=None, description="Why it is not ready.")


class ReloadAnswer(BaseModel):
    detail: str = Field(description="A summary (on a 422: what failed).")
    bundles: list[BundleReload] = Field(description="What the worker answering did.")
    current: list[str] = Field(description="Each model's current 'id@version', afterwards.")
    generation: int | None = Field(
        default=None,
        description="The replica's reload generation this reload made, which its other "
        "workers follow (null: a server of one worker).",
    )
    workers: list[WorkerState] = Field(
        default_factory=list,
        description="Every live worker of the replica once it followed the reload, or as it "
        f"was after {FOLLOW_TIMEOUT_S:g} s (empty: a server of one worker).",
    )


@router.post(
    "/admin/models/reload",
    response_model=ReloadAnswer,
    responses={
        401: {"model": Problem, "description": "No admin key, or a wrong one."},
        403: {"model": Problem, "description": "The server has no admin keys: the route is off."},
        422: {
            "model": ReloadAnswer,
            "description": "A bundle failed (its checksums, its probe frame, a second bundle of "
            "its model id): it changed nothing; the others were applied. Or a worker of the "
            "replica could not serve what the reload made current: it is not ready.",
        },
    },
)
async def reload_models(state: State, admin: Admin) -> JSONResponse:
    """Rescan the models folder and serve its new or changed bundles without a restart, each
    verified first (checksums, a probe frame through each graph) and then made current in one
    step; sessions keep the version they started with."""
    results = [r.as_dict() for r in await state.loader.reload()]
    failed = [r for r in results if r["outcome"] == "failed"]
    if not failed and len(state.models):
        state.ready, state.load_error = True, None  # a start-up that failed is repaired
    publish_versions(state)
    counts: dict[str, int] = {}
    for r in results:
        counts[r["outcome"]] = counts.get(r["outcome"], 0) + 1
    summary = ", ".join(f"{n} {outcome}" for outcome, n in sorted(counts.items()))
    detail = f"{len(results)} bundles: {summary or 'none'}"
    if failed:
        detail += "; " + "; ".join(f"{r['bundle']}: {r['detail']}" for r in failed)
    body: dict[str, Any] = {
        "detail": detail,
        "bundles": results,
        "current": [s.name for s in state.models.current()],
    }
    stopped = False
    if state.loader.replica is not None:
        stopped = await _tell_the_replica(state, state.loader.replica, body)
    log.info("models reloaded", extra={"admin": admin, "summary": body["detail"]})
    return JSONResponse(body, status_code=422 if failed or stopped else 200)


async def _tell_the_replica(state: AppState, replica: ReplicaFolder, body: dict[str, Any]) -> bool:
    """Publish this worker's reload to the replica's others, then wait (at most
    :data:`FOLLOW_TIMEOUT_S`) until each live one has followed it, and add them to the answer;
    whether one of them stopped serving (it could not follow)."""
    body["generation"] = generation = state.loader.publish()
    replica.write_snapshot(snapshot(state))
    deadline = time.monotonic() + FOLLOW_TIMEOUT_S
    while True:
        workers = sorted(replica.snapshots().values(), key=lambda w: int(w["pid"]))
        if time.monotonic() >= deadline or all(w["generation"] >= generation for w in workers):
            break
        await asyncio.sleep(FOLLOW_INTERVAL_S / 5)
    body["workers"] = [{k: w.get(k) for k in WorkerState.model_fields} for w in workers]
    lagging = [w for w in workers if w["generation"] < generation or not w["ready"]]
    body["detail"] += f"; {len(workers) - len(lagging)} of {len(workers)} workers serve it"
    if lagging:
        body["detail"] += "; " + "; ".join(
            f"worker {w['pid']}: {w['detail'] or 'still following'}" for w in lagging
        )
    return any(not w["ready"] for w in lagging)


def snapshot(state: AppState) -> dict[str, Any]:
    """This worker as the replica's others see it (:mod:`service.replica`)."""
    return {
        "generation": state.loader.generation,
        "current": [s.name for s in state.models.current()],
        "ready": state.ready,
        "detail": state.load_error,
        "windows": state.metrics.window_sums(),
    }


async def follow_replica(state: AppState, replica: ReplicaFolder) -> None:
    """A worker of a replica: follow the reloads its other workers answer, and keep this
    worker's snapshot current (the followers' count, the calibration windows)."""
    retry_at = math.inf
    while True:
        await asyncio.sleep(FOLLOW_INTERVAL_S)
        try:
            published = replica.published()
            loaded = state.ready or state.load_error is not None  # start-up is over
            due = state.loader.generation != (published.generation if published else 0)
            if published and loaded and (due or time.monotonic() >= retry_at):
                retry_at = math.inf
                results, missing = await state.loader.follow(published)
                publish_versions(state)
                if missing:
                    why = [str(r.detail) for r in results if r.outcome == "failed"]
                    state.ready = False
                    state.load_error = (
                        f"this worker cannot serve {', '.join(missing)}, which the replica's "
                        f"reload {published.generation} made current: "
                        + ("; ".join(why) or "its models folder does not hold it")
                    )
                    retry_at = time.monotonic() + RETRY_INTERVAL_S
                    log.error("reload not followed", extra={"error": state.load_error})
                elif len(state.models) and not state.ready:
                    state.ready, state.load_error = True, None
            replica.write_snapshot(snapshot(state))
        except Exception:  # the follower must outlive a bad moment (a full disk, say)
            log.exception("following the replica's reloads failed")


def publish_versions(state: AppState) -> None:
    """The loaded versions as the metrics' ``hynn_model_version`` gauge."""
    state.metrics.model_versions(
        [(s.model_id, s.version, state.models.is_current(s)) for s in state.models.loaded()]
    )
