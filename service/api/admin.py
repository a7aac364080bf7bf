"""Operators' routes, behind the admin keys (``HYNN_ADMIN_KEYS``; none: 403): loading new model
versions without a restart (docs/decisions/005-model-versions.md)."""

from __future__ import annotations

import logging
from typing import Any, Literal

from fastapi import APIRouter
from fastapi.responses import JSONResponse
from pydantic import BaseModel, Field

from service.api.deps import Admin, AppState, State
from service.api.schemas import Problem

log = logging.getLogger("service.api.admin")
router = APIRouter()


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


class ReloadAnswer(BaseModel):
    detail: str = Field(description="A summary (on a 422: what failed).")
    bundles: list[BundleReload]
    current: list[str] = Field(description="Each model's current 'id@version', afterwards.")


@router.post(
    "/admin/models/reload",
    response_model=ReloadAnswer,
    responses={
        401: {"model": Problem, "description": "No admin key, or a wrong one."},
        403: {"model": Problem, "description": "The server has no admin keys: the route is off."},
        422: {
            "model": ReloadAnswer,
            "description": "A bundle failed (its checksums, its probe frame, a second bundle of "
            "its model id): it changed nothing; the others were applied.",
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
    log.info("models reloaded", extra={"admin": admin, "summary": detail})
    body: dict[str, Any] = {
        "detail": detail,
        "bundles": results,
        "current": [s.name for s in state.models.current()],
    }
    return JSONResponse(body, status_code=422 if failed else 200)


def publish_versions(state: AppState) -> None:
    """The loaded versions as the metrics' ``hynn_model_version`` gauge."""
    state.metrics.model_versions(
        [(s.model_id, s.version, state.models.is_current(s)) for s in state.models.loaded()]
    )
