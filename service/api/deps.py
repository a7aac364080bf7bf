"""Dependencies the routes receive: the app's shared state and the caller's identity."""

from __future__ import annotations

import hashlib
import secrets
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated

from fastapi import Depends, HTTPException, Request
from fastapi.security import APIKeyHeader

from service.api.live_hub import LiveHub
from service.inference.loading import Loader
from service.inference.registry import ModelRegistry
from service.observability import Metrics
from service.quotas import ANONYMOUS, HeldRefusals, RateBudget, Slots, Turns
from service.settings import Settings
from service.store.records import SessionStore
from wire import API_KEY_HEADER


class ApiKeysError(ValueError):
    """The configured API keys cannot be used (a start-up error, with the file and line)."""


@dataclass(frozen=True)
class ApiKeys:
    """The accepted ``X-API-Key`` values, as SHA-256 digests, and the owner each one names.

    An entry is ``ID:KEY`` or a bare ``KEY``. ``ID:KEY``'s owner (of sessions, feeds and
    budgets) is ``ID``, so a key is rotated by listing the same ID with the new key until every
    client has it: both are accepted and the sessions stay the ID's. A bare key's owner is
    ``sha256(KEY)[:32]`` (hex), so it cannot be rotated without orphaning its sessions; listing
    ``<that digest>:KEY`` keeps them and makes it rotatable. A key containing ``:`` needs an ID.
    """

    entries: tuple[tuple[bytes, str], ...] = ()  # (sha256 of the key's bytes, owner)

    @classmethod
    def from_settings(cls, settings: Settings) -> ApiKeys:
        """``HYNN_API_KEYS`` and the lines of ``HYNN_API_KEYS_FILE`` (read now: at start-up)."""
        return cls.read(settings.api_keys, settings.api_keys_file, "HYNN_API_KEYS", "API keys")

    @classmethod
    def admin_from_settings(cls, settings: Settings) -> ApiKeys:
        """The operators' keys (``POST /admin/...``): ``HYNN_ADMIN_KEYS`` and the lines of
        ``HYNN_ADMIN_KEYS_FILE``, entries of the same form."""
        return cls.read(
            settings.admin_keys, settings.admin_keys_file, "HYNN_ADMIN_KEYS", "admin keys"
        )

    @classmethod
    def read(cls, listed: list[str], path: Path | None, variable: str, kind: str) -> ApiKeys:
        """The ``listed`` entries (from ``variable``) and the lines of the file of ``kind``
        (``API keys``) at ``path``."""
        entries = [(e, variable) for e in listed]
        if path is not None:
            try:
                text = path.read_text(encoding="utf-8")
            except (OSError, UnicodeDecodeError) as exc:
                raise ApiKeysError(f"cannot read the {kind} file {path}: {exc}") from None
            for n, line in enumerate(text.splitlines(), start=1):
                line = line.strip()
                if line and not line.startswith("#"):
                    entries.append((line, f"{path}, line {n}"))
        owners: dict[bytes, str] = {}
        for entry, where in entries:
            digest, owner = _parse_entry(entry.strip(), where)
            if owners.setdefault(digest, owner) != owner:
                raise ApiKeysError(f"{where}: this key is already listed for another ID")
        return cls(tuple(owners.items()))

    def owner(self, offered: str | None) -> str | None:
        """The owner of the offered key, or None when no keys are configured; else 401.

        The offered key is hashed and compared, as bytes, with every configured digest (no
        early exit): the time taken says nothing about which key, or how much of one, matched,
        and a header that is not ASCII is a 401 like any other wrong key."""
        if not self.entries:
            return None
        found = self.lookup(offered)
        if found is None:
            raise HTTPException(401, f"a valid {API_KEY_HEADER} header is required")
        return found

    def lookup(self, offered: str | None) -> str | None:
        """The owner of the offered key, or None for no key or a wrong one (no exception)."""
        found = None
        if offered is not None:
            digest = hashlib.sha256(_wire_bytes(offered)).digest()
            for known, owner in self.entries:
                if secrets.compare_digest(digest, known):
                    found = owner
        return found


def _parse_entry(entry: str, where: str) -> tuple[bytes, str]:
    """``ID:KEY`` or ``KEY`` -> (the key's digest, its owner)."""
    owner, sep, key = entry.partition(":")
    if not sep:
        owner, key = "", entry
    if not key or (sep and not owner):
        raise ApiKeysError(f"{where}: an API key entry is 'ID:KEY' or 'KEY', with neither empty")
    if any(c.isspace() or not c.isprintable() for c in entry):
        raise ApiKeysError(f"{where}: an API key entry has no spaces or control characters")
    if owner == ANONYMOUS:
        raise ApiKeysError(f"{where}: the ID {ANONYMOUS!r} means no API key; pick another")
    raw = key.encode()
    return hashlib.sha256(raw).digest(), owner or hashlib.sha256(raw).hexdigest()[:32]


def _wire_bytes(value: str) -> bytes:
    """A header's bytes as sent: ASGI servers decode headers as Latin-1."""
    try:
        return value.encode("latin-1")
    except UnicodeEncodeError:  # not from a server's headers; it cannot match a wire key
        return value.encode("utf-8", "surrogatepass")


@dataclass
class AppState:
    """What the routes share: configuration, models, sessions and metrics."""

    settings: Settings
    store: SessionStore
    metrics: Metrics = field(default_factory=Metrics)
    #: The loaded versions of every model, and which one each model id names.
    models: ModelRegistry = field(init=False)
    #: Loads bundles into ``models`` (start-up, ``POST /admin/models/reload``).
    loader: Loader = field(init=False)
    ready: bool = False
    in_flight: int = 0  # /locate requests being served (a hint for the micro-batchers)
    load_error: str | None = None
    #: Per-key limits (this worker's share): frames and session creations per second, live
    #: feeds, /stream sockets.
    frame_budget: RateBudget = field(init=False)
    stream_opens: RateBudget = field(init=False)
    creation_budget: RateBudget = field(init=False)
    turns: Turns = field(init=False)
    held_refusals: HeldRefusals = field(init=False)
    feeds: Slots = field(init=False)
    streams: Slots = field(init=False)
    #: The accepted API keys and their owners, and the operators' (read once, at start-up).
    api_keys: ApiKeys = field(init=False)
    admin_keys: ApiKeys = field(init=False)
    #: The live feeds' pollers of the session store: one per owner, whatever its feeds.
    live: LiveHub = field(init=False)

    def __post_init__(self) -> None:
        s = self.settings
        self.models = ModelRegistry(s.model_versions_kept)
        self.loader = Loader(
            self.models, s, self.metrics.observe_inference, in_flight=lambda: self.in_flight
        )
        self.frame_budget = RateBudget(s.frames_per_s_per_key, s.frame_burst_per_key)
        self.creation_budget = RateBudget(
            s.sessions_per_s_per_key, s.session_burst_per_key, "session creations", "session_rate"
        )
        self.stream_opens = RateBudget(
            s.stream_opens_per_s_per_key, s.stream_open_burst_per_key, "stream opens", "stream_rate"
        )
        self.turns = Turns(
            s.max_in_flight_per_key, s.max_waiting_per_key, s.max_in_flight_per_key_shared
        )
        self.held_refusals = HeldRefusals(s.refusal_hold_s, s.max_held_refusals_per_key)
        self.feeds = Slots("feeds", s.max_feeds_per_key, s.max_feeds)
        self.streams = Slots("streams", s.max_streams_per_key, s.max_streams)
        self.api_keys = ApiKeys.from_settings(s)
        self.admin_keys = ApiKeys.admin_from_settings(s)
        self.live = LiveHub(self.store, s.live_min_interval_s, s.live_max_limit)


async def get_state(request: Request) -> AppState:
    """Async, like every dependency here: FastAPI runs a plain ``def`` dependency in its
    threadpool, and that hand-off cost more than the model on every /locate."""
    state: AppState = request.app.state.hynn
    return state


State = Annotated[AppState, Depends(get_state)]
_api_key = APIKeyHeader(
    name=API_KEY_HEADER,
    auto_error=False,
    description="Required by a server started with API keys (HYNN_API_KEYS, "
    "hynn serve --api-keys-file); a server without keys accepts every request.",
)


async def get_caller(state: State, key: Annotated[str | None, Depends(_api_key)]) -> str | None:
    """The caller's identity (its key's owner, see :class:`ApiKeys`), or None when keys are
    not configured."""
    return state.api_keys.owner(key)


Caller = Annotated[str | None, Depends(get_caller)]


async def get_admin(state: State, key: Annotated[str | None, Depends(_api_key)]) -> str:
    """The operator calling an admin route (its admin key's owner): 403 on a server without
    admin keys (the admin routes are never open), 401 without a valid admin key."""
    if not state.admin_keys.entries:
        raise HTTPException(
            403,
            "this server has no admin keys, so its admin routes are off: list some in "
            "HYNN_ADMIN_KEYS or HYNN_ADMIN_KEYS_FILE (hynn serve --admin-keys-file)",
        )
    owner = state.admin_keys.lookup(key)
    if owner is None:
        raise HTTPException(401, f"an admin key in the {API_KEY_HEADER} header is required")
    return owner


Admin = Annotated[str, Depends(get_admin)]


async def charge_creation(state: State, caller: Caller) -> None:
    """Spend one of the caller's session creations (429 past its rate), before the body is
    validated: a flood of creations is refused at the cost of a header check."""
    state.creation_budget.charge(caller)


CreationAllowed = Annotated[None, Depends(charge_creation)]
