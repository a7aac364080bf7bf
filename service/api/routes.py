"""HTTP routes: sessions, ``/locate`` (JSON, msgpack or raw float32), models, health, metrics."""

from __future__ import annotations

import hashlib
import time
from functools import partial
from typing import Annotated, Any

import orjson
from fastapi import APIRouter, Header, HTTPException, Request, Response

from csi.geometry import N_ANTENNAS
from service.api.deps import AppState, Caller, CreationAllowed, State
from service.api.locate_schemas import (
    LocateBatchResponse,
    LocateResponse,
    OdometryResult,
    OdometryUpdate,
)
from service.api.payloads import BYTES_PER_ANTENNA, media_type, parse_batch, parse_locate
from service.api.schemas import (
    FilteredState,
    KalmanOptions,
    ModelInfo,
    Problem,
    SessionCreate,
    SessionInfo,
    SessionReset,
)
from service.locating import (
    filtered_dict,
    load_on_miss,
    locate_frames,
    named_model,
    pinned_model,
    session_of,
)
from service.observability import drift_limits, label_model
from service.store.records import (
    IdempotencyConflict,
    SessionNotFound,
    SessionRecord,
)
from service.tracking.errors import NotInitialisedError, OutOfOrderError
from service.tracking.fixes import misfitting, outside_share
from service.tracking.session import apply_odometry, new_session, reset
from service.tracking.state import FilterState
from wire import IDEMPOTENCY_KEY_HEADER, JSON, MSGPACK, OCTET

router = APIRouter()

_ERRORS: dict[int | str, dict[str, Any]] = {
    code: {"model": Problem, "description": text}
    for code, text in {
        401: "Missing or wrong API key (a server started with API keys).",
        403: "The session belongs to another API key.",
        404: "Unknown session, model or version; POST /sessions: no model for the array and "
        "antennas.",
        409: "Out-of-order frame, a different frame at the timestamp of one already applied, "
        "odometry before any position, several models fit the request (name one), or the "
        "session's model version is no longer served (reset the session).",
        413: "Body over the limit.",
        415: "Unsupported Content-Type.",
        422: "Invalid request: the message says what to fix.",
        429: "This API key is over one of its limits (frames per second, session creations "
        "per second, live sessions under the 'refuse' policy): retry after Retry-After.",
        503: "Models still loading, the server at a limit of its own (sessions, queued frames) "
        "or the session store unavailable: retry after Retry-After.",
    }.items()
}
_RETRY_AFTER = {
    "Retry-After": {
        "description": "Whole seconds to wait before trying again (at least 1).",
        "schema": {"type": "integer"},
    }
}
_ERRORS[429]["headers"] = _ERRORS[503]["headers"] = _RETRY_AFTER
#: Routes whose JSON body FastAPI parses: a body that is not JSON at all is its 400.
_PARSED_BODY_ERRORS = {
    **_ERRORS,
    400: {"model": Problem, "description": "The body is not JSON."},
}


def _body_schema(ref: str, octet: dict[str, Any]) -> dict[str, Any]:
    """requestBody of a route that parses its body itself: JSON, msgpack or raw float32."""
    schema = {"$ref": f"#/components/schemas/{ref}"}
    return {
        "requestBody": {
            "required": True,
            "content": {
                JSON: {"schema": schema},
                MSGPACK[0]: {"schema": schema},
                OCTET: {"schema": {"type": "string", "format": "binary", **octet}},
            },
        }
    }


#: One frame of float32 features: a whole number of antennas, 1 to 64.
_ONE_FRAME = {
    "minLength": BYTES_PER_ANTENNA,
    "maxLength": N_ANTENNAS * BYTES_PER_ANTENNA,
    "description": f"Little-endian float32 features, a multiple of {BYTES_PER_ANTENNA} bytes "
    "(A * 200 values in the order of csi.features); metadata in the query.",
}
_FRAMES = {
    "minLength": BYTES_PER_ANTENNA,
    "description": "Frames of little-endian float32 features back to back, as many as "
    f"?timestamps= lists, each A * {BYTES_PER_ANTENNA} bytes.",
}


# --- helpers ----------------------------------------------------------------------------------


def _session_info(record: SessionRecord, state: AppState) -> SessionInfo:
    served = state.models.get(record.model_id, record.model_version) or state.models.get(
        record.model_id
    )
    f = record.filter
    x = f.position_velocity() if record.kalman_enabled else None
    tuned = record.kalman_enabled and record.kalman.mode == "tuned"
    share = outside_share(f.fit) if tuned else None
    return SessionInfo(
        session_id=record.session_id,
        model_id=record.model_id,
        model_version=record.model_version,
        n_antennas=served.model.manifest.n_antennas if served else 0,
        kalman=KalmanOptions.of(record.kalman, enabled=record.kalman_enabled),
        created_at=record.created_at,
        last_timestamp=f.t,
        frames=record.frames,
        accepted=record.accepted,
        rejected=record.rejected,
        state=_filtered_state(x, f) if x else None,
        covariance=[row[:2] for row in f.P[:2]] if x and f.P else None,
        fixes_outside=share,
        misfit=misfitting(share),
    )


def _filtered_state(x: list[float], f: FilterState) -> FilteredState:
    ux = f.x if f.model == "unicycle" else None  # [x, y, heading, v, omega, wheel scale]
    heading = ux[2] if ux else None
    scale = ux[5] if ux and len(ux) > 5 else None  # (a session stored without the scale)
    return FilteredState(x=x[0], y=x[1], vx=x[2], vy=x[3], heading=heading, wheel_scale=scale)


class _InFlight:
    """Counts a /locate request as in flight (a hint for the micro-batchers) while it runs; a
    plain class: ``asynccontextmanager``'s generator costs microseconds on every frame."""

    __slots__ = ("state",)

    def __init__(self, state: AppState) -> None:
        self.state = state

    async def __aenter__(self) -> None:
        self.state.in_flight += 1

    async def __aexit__(self, *exc: object) -> None:
        self.state.in_flight -= 1


def _json(payload: dict[str, Any], status: int = 200) -> Response:
    body = orjson.dumps(payload, option=orjson.OPT_SERIALIZE_NUMPY)
    return Response(body, status_code=status, media_type=JSON)


# --- sessions ---------------------------------------------------------------------------------


@router.post(
    "/sessions", status_code=201, response_model=SessionInfo, responses=_PARSED_BODY_ERRORS
)
async def create_session(
    _: CreationAllowed,
    body: SessionCreate,
    state: State,
    caller: Caller,
    response: Response,
    idempotency_key: Annotated[
        str | None,
        Header(
            alias=IDEMPOTENCY_KEY_HEADER,
            min_length=1,
            max_length=255,
            description="A client's name for this creation (a UUID): the same key with the same "
            "body within the session idle time answers 201 with the session it created (and "
            "`Idempotent-Replayed: true`) instead of a second session; with another body, 422.",
        ),
    ] = None,
) -> SessionInfo:
    """Start a robot session: which model, how to filter, optionally where it starts."""
    served = await named_model(state, body.model, body.array, body.n_antennas)
    model = served.model
    record = new_session(
        model.model_id,
        model.r_m2,
        owner=caller,
        kalman=body.kalman.config(),
        kalman_enabled=body.kalman.enabled,
        pose=body.initial_pose.as_list() if body.initial_pose is not None else None,
        heading=body.initial_pose.yaw if body.initial_pose is not None else None,
        area=body.area.to_area() if body.area is not None else None,
    )
    record.model_version = model.version
    fingerprint = hashlib.sha256(body.model_dump_json().encode()).hexdigest()
    try:
        stored = await state.store.create(record, idempotency_key, fingerprint)
    except IdempotencyConflict:
        raise HTTPException(
            422, "this Idempotency-Key was already used with a different body; use a new key"
        ) from None
    if stored.session_id != record.session_id:
        response.headers["Idempotent-Replayed"] = "true"
    return _session_info(stored, state)


@router.get("/sessions/{session_id}", response_model=SessionInfo, responses=_ERRORS)
async def get_session(session_id: str, state: State, caller: Caller) -> SessionInfo:
    return _session_info(await session_of(state, session_id, caller), state)


@router.delete("/sessions/{session_id}", status_code=204, responses=_ERRORS)
async def delete_session(session_id: str, state: State, caller: Caller) -> Response:
    await session_of(state, session_id, caller)
    await state.store.delete(session_id)
    return Response(status_code=204)


@router.post(
    "/sessions/{session_id}/reset", response_model=SessionInfo, responses=_PARSED_BODY_ERRORS
)
async def reset_session(
    session_id: str, state: State, caller: Caller, body: SessionReset | None = None
) -> SessionInfo:
    """Re-initialise the filter at a pose, or at the next frame (like robot_localization's
    set_pose). The session keeps its model's version unless the body names a model; a session
    whose version is no longer served moves to its model's current one."""
    record = await session_of(state, session_id, caller)
    named = body.model if body is not None else None
    if named is None:
        await load_on_miss(state, record.model_id, record.model_version)
    served = await named_model(state, named or record.model_id, None, None)
    if named is None:
        served = state.models.get(record.model_id, record.model_version) or served
    model = served.model
    given = body.pose if body is not None else None
    pose = given.as_list() if given is not None else None
    heading = given.yaw if given is not None else None

    def change(rec: SessionRecord) -> SessionRecord:
        rec.model_id, rec.model_version = model.model_id, model.version
        return reset(rec, model.r_m2, pose, heading)

    try:
        record = await state.store.update(session_id, change)
        return _session_info(record, state)
    except SessionNotFound:
        raise HTTPException(404, f"session {session_id!r} ended meanwhile") from None


@router.post(
    "/sessions/{session_id}/odometry",
    response_model=OdometryResult,
    responses=_PARSED_BODY_ERRORS,
)
async def session_odometry(
    session_id: str, body: OdometryUpdate, state: State, caller: Caller
) -> OdometryResult:
    """An odometry-only update between CSI frames: the twist of nav_msgs/Odometry (v, omega
    and their variances) at ``timestamp``, on the frames' clock. The filter predicts to it and
    applies the odometry (a robot's first one switches its session to the unicycle model)."""
    state.frame_budget.charge(caller, 1)  # an update costs the filter what a frame does
    record = await session_of(state, session_id, caller)
    model = (await pinned_model(state, record)).model
    twist = body.to_filter()
    try:
        step = await state.store.update(
            session_id, lambda rec: apply_odometry(rec, model.r_m2, body.timestamp, twist)
        )
    except (OutOfOrderError, NotInitialisedError) as exc:
        raise HTTPException(409, str(exc)) from None
    except SessionNotFound:
        raise HTTPException(404, f"session {session_id!r} ended meanwhile") from None
    if step is None:
        return OdometryResult(timestamp=body.timestamp, filtered=None, covariance=None)
    return OdometryResult(
        timestamp=body.timestamp,
        filtered=FilteredState.model_validate(filtered_dict(step)),
        covariance=step.P[:2, :2].tolist(),
    )


# --- locate -----------------------------------------------------------------------------------


@router.post(
    "/locate",
    response_model=LocateResponse,
    responses=_ERRORS,
    openapi_extra=_body_schema("LocateRequest", _ONE_FRAME),
)
async def locate(request: Request, state: State, caller: Caller) -> Response:
    """Locate one frame. JSON or msgpack body (see LocateRequest), or raw little-endian float32
    features with ``session_id``, ``model``, ``array``, ``timestamp`` and ``layout`` in the
    query, and the robot's odometry as ``odom_v``, ``odom_omega``, ``odom_v_var`` and
    ``odom_omega_var`` (all four or none)."""
    start = time.perf_counter()
    async with _InFlight(state):
        ctype = media_type(request.headers.get("content-type"))
        meta, frame = parse_locate(await request.body(), ctype, request.query_params)
        state.frame_budget.charge(caller, 1)
        served, results = await locate_frames(
            state, caller, meta, [frame], partial(label_model, request)
        )
    out = results[0]
    out.update(
        model_id=served.model_id,
        model_version=served.version,
        session_id=meta.session_id,
        latency_ms=(time.perf_counter() - start) * 1000.0,
    )
    return _json(out)


@router.post(
    "/locate/batch",
    response_model=LocateBatchResponse,
    responses=_ERRORS,
    openapi_extra=_body_schema("LocateBatchRequest", _FRAMES),
)
async def locate_batch(request: Request, state: State, caller: Caller) -> Response:
    """Locate many frames at once: stateless, or one session's frames in timestamp order.
    Raw float32 bodies hold the frames back to back, with ``?timestamps=t1,t2,...``."""
    start = time.perf_counter()
    async with _InFlight(state):
        ctype = media_type(request.headers.get("content-type"))
        meta, frames = parse_batch(
            await request.body(), ctype, request.query_params, state.settings.max_batch_frames
        )
        state.frame_budget.charge(caller, len(frames))
        served, results = await locate_frames(
            state, caller, meta, frames, partial(label_model, request)
        )
    return _json(
        {
            "model_id": served.model_id,
            "model_version": served.version,
            "session_id": meta.session_id,
            "results": results,
            "latency_ms": (time.perf_counter() - start) * 1000.0,
        }
    )


# --- models, health, metrics ------------------------------------------------------------------


@router.get("/models", response_model=list[ModelInfo], responses=_ERRORS)
async def list_models(state: State, caller: Caller) -> list[dict[str, Any]]:
    """Every loaded version of every bundle with its manifest figures (validation covariance,
    test metrics), and whether it is the version its model id names (``current``)."""
    out, pooled = [], state.metrics.pooled()  # the replica's windows, read once
    for s in state.models.loaded():
        live = state.metrics.calibration_of(s.model_id, s.version, pooled)
        out.append(
            {
                **s.model.describe(),
                "current": state.models.is_current(s),
                "live_calibration": live and {**live, "limits": drift_limits()},
            }
        )
    return out
