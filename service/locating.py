"""Locating frames, whatever carried them: model choice, inference, the session's filter.

The HTTP routes (and any other transport) translate their input into :class:`LocateMeta` and
:class:`Frame` objects and call :func:`locate_frames`; errors are ``HTTPException`` (status and
message) or :class:`~service.api.payloads.PayloadError`, which every transport reports the same way.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
from fastapi import HTTPException

from csi.bundle import BundleManifest, stated_covariance
from service.api.admin import publish_versions
from service.api.deps import AppState
from service.api.locate_schemas import LocateMeta
from service.api.payloads import Frame, PayloadError
from service.inference.registry import RetiredVersion, Served, UnknownModel, split_name
from service.store.records import TRAIL_FLAGS, SessionNotFound, SessionRecord
from service.tracking.errors import OutOfOrderError
from service.tracking.fixes import misfitting
from service.tracking.session import apply_frames
from service.tracking.state import Odometry, StepResult


def _check_ready(state: AppState) -> None:
    if not state.ready:
        detail = state.load_error or "models are still loading; retry shortly"
        raise HTTPException(503, detail, headers={"Retry-After": "1"})


def resolve_model(
    state: AppState,
    name: str | None,
    array: str | None,
    n_antennas: int | None,
    unserved: int = 404,
) -> Served:
    """The named model (``id``: its current version; ``id@version``), or the current version of
    the one model for the array and antenna count: several -> 409; none -> ``unserved`` (404
    when the request named them, 422 when a frame's shape implied them)."""
    _check_ready(state)
    if name is not None:
        try:
            return state.models.find(name)
        except UnknownModel as exc:
            raise HTTPException(404, str(exc)) from None
    found = [
        s
        for s in state.models.current()
        if (array is None or s.model.manifest.array == array)
        and (n_antennas is None or s.model.manifest.n_antennas == n_antennas)
    ]
    if len(found) != 1:
        what = f"array={array}, antennas={n_antennas}"
        known = [
            (s.model_id, s.model.manifest.array, s.model.manifest.n_antennas)
            for s in state.models.current()
        ]
        status, reason = (unserved, "no model") if not found else (409, "several models")
        raise HTTPException(status, f"{reason} for {what}; name one with 'model' (known: {known})")
    return found[0]


async def load_on_miss(state: AppState, model_id: str, version: str | None) -> None:
    """Load a version this server lacks from its models folder, when the folder holds it (a
    session started on a replica that reloaded before this one): it serves, not current."""
    if version is None or not state.ready or state.models.get(model_id, version) is not None:
        return
    if await state.loader.fetch(model_id, version) is not None:
        publish_versions(state)


async def named_model(
    state: AppState,
    name: str | None,
    array: str | None,
    n_antennas: int | None,
    unserved: int = 404,
) -> Served:
    """:func:`resolve_model`, a named version this server lacks loaded first if it can be."""
    if name is not None:
        await load_on_miss(state, *split_name(name))
    return resolve_model(state, name, array, n_antennas, unserved)


async def pinned_model(state: AppState, record: SessionRecord) -> Served:
    """:func:`session_model`, the session's version loaded first if this server lacks it."""
    await load_on_miss(state, record.model_id, record.model_version)
    return session_model(state, record)


def session_model(state: AppState, record: SessionRecord) -> Served:
    """The version a session is pinned to (a record without one: the current version); 409
    when it retired, telling the client to reset the session onto the current one."""
    _check_ready(state)
    try:
        return state.models.pinned(record.model_id, record.model_version)
    except RetiredVersion as exc:
        raise HTTPException(
            409,
            f"{exc}: reset the session (POST /sessions/{record.session_id}/reset) to move it "
            f"to {exc.current}",
        ) from None
    except UnknownModel as exc:
        raise HTTPException(404, str(exc)) from None


def _names(name: str, served: Served) -> bool:
    """Does a request's model name (an id, or ``id@version``) name this version?"""
    model_id, version = split_name(name)
    return model_id == served.model_id and version in (None, served.version)


async def session_of(state: AppState, session_id: str, caller: str | None) -> SessionRecord:
    try:
        record = await state.store.get(session_id)
    except SessionNotFound:
        raise HTTPException(404, f"unknown session {session_id!r} (expired or deleted?)") from None
    if record.owner != caller:
        raise HTTPException(403, "this session belongs to another API key")
    return record


def _result(
    t: float,
    raw_m: np.ndarray,
    step: StepResult | None,
    std_m: np.ndarray | None = None,
    corr: float | None = None,
) -> dict[str, Any]:
    out: dict[str, Any] = {
        "timestamp": t,
        "raw": {"x": float(raw_m[0]), "y": float(raw_m[1])},
        "raw_std": None if std_m is None else {"x": float(std_m[0]), "y": float(std_m[1])},
        "raw_corr": corr,
        "filtered": None,
        "covariance": None,
        "accepted": None,
        "reinitialised": False,
        "reverted": False,
        "mahalanobis2": None,
        "fixes_outside": None,
        "misfit": None,
    }
    if step is not None:
        out["filtered"] = filtered_dict(step)
        out["covariance"] = step.P[:2, :2].tolist()
        out["accepted"] = step.accepted
        out["reinitialised"] = step.reinitialised
        out["reverted"] = step.reverted
        out["mahalanobis2"] = step.mahalanobis2
        out["fixes_outside"] = step.fixes_outside
        out["misfit"] = misfitting(step.fixes_outside)
    return out


def filtered_dict(step: StepResult) -> dict[str, Any]:
    """The filtered state; ``heading`` and ``wheel_scale`` only once the session has them
    (odometry), ``cloud`` only in the ``mcl`` mode."""
    out: dict[str, Any] = dict(zip(("x", "y", "vx", "vy"), map(float, step.x), strict=True))
    if step.heading is not None:
        out["heading"] = step.heading
    if step.wheel_scale is not None:
        out["wheel_scale"] = step.wheel_scale
    if step.cloud is not None:
        out["cloud"] = step.cloud.tolist()
    return out


def _checked_times(frames: list[Frame], m: BundleManifest, session: bool) -> list[float]:
    """The frames' timestamps, once every frame has the model's antennas and the timestamps
    are in order (strictly, for a session: its timestamp names one frame)."""
    for i, frame in enumerate(frames):
        if frame.n_antennas != m.n_antennas:
            raise PayloadError(
                f"frame {i} has {frame.n_antennas} antennas; model {m.model_id!r} needs "
                f"{m.n_antennas} (antennas {m.antenna_indices[:4]}... of the {m.array})"
            )
    times = [f.timestamp for f in frames]
    if any(b < a for a, b in zip(times, times[1:], strict=False)):
        raise PayloadError("frames must be in timestamp order")
    if session:
        same = next((i for i in range(1, len(times)) if times[i] == times[i - 1]), None)
        if same is not None:
            raise PayloadError(
                f"frames {same - 1} and {same} share the timestamp {times[same]} s: a "
                "session's frames need increasing timestamps"
            )
    return times


async def locate_frames(
    state: AppState,
    caller: str | None,
    meta: LocateMeta,
    frames: list[Frame],
    on_model: Callable[[str], None] | None = None,
) -> tuple[Served, list[dict[str, Any]]]:
    """Infer all frames in one batch, then run them through the session's filter, in order.

    ``on_model`` hears which model serves the frames as soon as it is known (the metrics
    label), before any check that may refuse them. A session's frames go to the version it is
    pinned to (loaded on a miss); a record stored before versions is pinned to the first one.
    """
    record = None
    if meta.session_id is not None:
        record = await session_of(state, meta.session_id, caller)
        served = await pinned_model(state, record)
        if meta.model is not None and not _names(meta.model, served):
            raise PayloadError(f"session uses model {served.name!r}, not {meta.model!r}")
    else:
        served = await named_model(state, meta.model, meta.array, frames[0].n_antennas, 422)
    model = served.model
    if on_model is not None:
        on_model(model.model_id)
    m = model.manifest
    times = _checked_times(frames, m, session=record is not None)
    feats = np.stack([f.to_features(m.feature_layout) for f in frames])  # float32
    started = time.perf_counter()
    out = (await served.batcher.predict(feats)).astype(float)
    inference_ms = (time.perf_counter() - started) * 1000.0
    out_m = out[:, :4] / 1000.0  # the position and its stds; a correlation has no unit
    raw_m, std_m = out_m[:, :2], (out_m[:, 2:4] if out.shape[1] >= 4 else None)
    bad = ~np.isfinite(out).all(axis=1)
    if bad.any():  # never feed the filter (or the client) a NaN
        raise PayloadError(
            f"the model gave no finite estimate for frame {int(np.argmax(bad))}: "
            "are the CSI values in the range of the training data?"
        )
    state.metrics.child(state.metrics.frames, model.model_id).inc(len(frames))
    stds: list[np.ndarray | None] = [None] * len(frames) if std_m is None else list(std_m)
    corrs: list[float | None] = [None] * len(frames)
    if out.shape[1] >= 5:
        corrs = [float(c) for c in out[:, 4]]
    if record is None:
        return served, [
            _result(t, z, None, s, c) for t, z, s, c in zip(times, raw_m, stds, corrs, strict=True)
        ]
    # The bundle's own per-frame uncertainty is the fix's R; else its validation covariance.
    fix_r = None
    if std_m is not None:
        fix_r = [stated_covariance(s, c) for s, c in zip(std_m, corrs, strict=True)]
    try:
        odometry = [f.odometry for f in frames]
        digests = [f.digest() for f in frames]

        def change(rec: SessionRecord) -> list[StepResult | None]:
            rec.model_version = rec.model_version or model.version
            return _filter_and_remember(
                rec, model.r_m2, times, raw_m, odometry, fix_r, stds, inference_ms, digests
            )

        steps = await state.store.update(record.session_id, change)
    except OutOfOrderError as exc:
        raise HTTPException(409, str(exc)) from None
    except SessionNotFound:
        raise HTTPException(404, f"session {record.session_id!r} ended meanwhile") from None
    new = [s for s in steps if s is not None and not s.replayed]  # a retry is no new fix
    rejected = sum(1 for s in new if not s.accepted)
    if rejected:
        state.metrics.child(state.metrics.rejected, model.model_id).inc(rejected)
    if record.kalman_enabled and record.kalman.mode == "tuned":
        nis = [s.fix_nis for s in new if s.fix_nis is not None]
        state.metrics.observe_fixes(model.model_id, model.version, nis)
    misfits = sum(1 for s in new if misfitting(s.fixes_outside))
    if misfits:
        state.metrics.child(state.metrics.misfits, model.model_id).inc(misfits)
    return served, [
        _result(t, z, step, s, c)
        for t, z, step, s, c in zip(times, raw_m, steps, stds, corrs, strict=True)
    ]


def _filter_and_remember(
    record: SessionRecord,
    r_m2: np.ndarray,
    times: list[float],
    raw_m: np.ndarray,
    odometry: Sequence[Odometry | None],
    fix_r: list[np.ndarray] | None,
    stds: Sequence[np.ndarray | None],
    inference_ms: float,
    digests: Sequence[str],
) -> list[StepResult | None]:
    """:func:`apply_frames`, then the new frames' results on the session's trail (a frame sent
    again is answered from the session and leaves no second row)."""
    before = record.frames
    steps = apply_frames(record, r_m2, times, raw_m, odometry, fix_r, digests)
    wall = round(time.time(), 3)
    rows: list[list[float | None]] = []
    first = len(times) - (record.frames - before)
    for seq, i in enumerate(range(first, len(times)), start=before + 1):
        step, std = steps[i], stds[i]
        row: list[float | None] = [seq, wall, round(times[i], 6)]
        row += [round(float(v), 4) for v in raw_m[i]]
        row += [None, None] if std is None else [round(float(v), 4) for v in std]
        if step is None:
            row += [None] * 5 + [0]
        else:
            p = step.P
            row += [round(float(step.x[0]), 4), round(float(step.x[1]), 4)]
            row += [round(float(v), 7) for v in (p[0, 0], p[0, 1], p[1, 1])]
            flags = TRAIL_FLAGS["accepted" if step.accepted else "rejected"]
            if step.reinitialised:
                flags |= TRAIL_FLAGS["reinitialised"]
                record.relocalisations += seq > 1  # the first fix only starts the filter
            if step.reverted:
                flags |= TRAIL_FLAGS["reverted"]
                record.reverts += 1
            row.append(flags)
        row.append(round(inference_ms, 3))
        rows.append(row)
    record.remember(rows)
    return steps
