"""Dependencies the routes receive: the app's shared state and the caller's identity."""

from __future__ import annotations

import hashlib
import secrets
from dataclasses import dataclass, field
from typing import Annotated

from fastapi import Depends, HTTPException, Request
from fastapi.security import APIKeyHeader

from service.inference import MicroBatcher, Model
from service.observability import Metrics
from service.quotas import FrameBudget, Slots
from service.sessions import SessionStore
from service.settings import Settings

API_KEY_HEADER = "X-API-Key"


@dataclass
class AppState:
    """What the routes share: configuration, models, sessions and metrics."""

    settings: Settings
    store: SessionStore
    metrics: Metrics = field(default_factory=Metrics)
    models: dict[str, Model] = field(default_factory=dict)
    batchers: dict[str, MicroBatcher] = field(default_factory=dict)
    ready: bool = False
    in_flight: int = 0  # /locate requests being served (a hint for the micro-batchers)
    load_error: str | None = None
    #: Per-key limits (this worker's share): frames per second, live feeds, /stream sockets.
    frame_budget: FrameBudget = field(init=False)
    feeds: Slots = field(init=False)
    streams: Slots = field(init=False)

    def __post_init__(self) -> None:
        s = self.settings
        self.frame_budget = FrameBudget(s.frames_per_s_per_key, s.frame_burst_per_key)
        self.feeds = Slots("feeds", s.max_feeds_per_key, s.max_feeds)
        self.streams = Slots("streams", s.max_streams_per_key, s.max_streams)


async def get_state(request: Request) -> AppState:
    """Async, like every dependency here: FastAPI runs a plain ``def`` dependency in its
    threadpool, and that hand-off cost more than the model on every /locate."""
    state: AppState = request.app.state.hynn
    return state


State = Annotated[AppState, Depends(get_state)]
_api_key = APIKeyHeader(
    name=API_KEY_HEADER,
    auto_error=False,
    description="Required by a server started with API keys (hynn serve --api-key, "
    "HYNN_API_KEYS); a server without keys accepts every request.",
)


async def get_caller(state: State, key: Annotated[str | None, Depends(_api_key)]) -> str | None:
    """The caller's identity (a digest of its API key), or None when keys are not configured."""
    keys = state.settings.api_keys
    if not keys:
        return None
    if key is None or not any(secrets.compare_digest(key, k) for k in keys):
        raise HTTPException(401, f"a valid {API_KEY_HEADER} header is required")
    return hashlib.sha256(key.encode()).hexdigest()[:32]


Caller = Annotated[str | None, Depends(get_caller)]
