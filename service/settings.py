"""Service configuration: flags of ``hynn serve`` and ``HYNN_*`` environment variables.

Worker processes of ``uvicorn --workers N`` are separate interpreters, so the CLI hands its flags
to them through the environment and every worker builds the same :class:`Settings`.

The limits below are what one API key (a tenant) may use, and what the whole process may use.
Their defaults are for a real deployment: a fleet of a few dozen robots per key at CSI rates
(a few frames a second each), a live map or two per key, on one host.
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal

from pydantic import Field
from pydantic_settings import BaseSettings, SettingsConfigDict

#: ONNX Runtime's spin-waiting (:attr:`Settings.intra_op_spinning`).
Spinning = Literal["during-runs", "always", "never"]

ENV_PREFIX = "HYNN_"


class Settings(BaseSettings):
    """Everything the app reads at start-up (``HYNN_<FIELD>`` in the environment)."""

    model_config = SettingsConfigDict(env_prefix=ENV_PREFIX, extra="ignore")

    models: Path = Field(
        default=Path("models"), description="Directory of bundles (or one bundle)."
    )
    variant: Literal["fp32", "int8"] = Field(default="fp32", description="ONNX variant to serve.")
    model_versions_kept: int = Field(
        default=2,
        ge=1,
        description="Versions of each model kept loaded, the current one included: a session "
        "pinned to an older one gets 409 and is moved to the current one by a reset.",
    )
    intra_op_threads: int = Field(default=2, ge=1, description="ONNX Runtime intra-op threads.")
    intra_op_spinning: Spinning = Field(
        default="during-runs",
        description="When ONNX Runtime's intra-op threads spin-wait for work instead of sleeping: "
        "'during-runs' (inside a run, and stopped as soon as the last run returns, so an idle "
        "or lightly loaded server holds no core), 'always' (between runs too: each thread keeps "
        "a core busy while any frames arrive) or 'never'.",
    )
    batching: bool = Field(default=True, description="Micro-batch concurrent requests per model.")
    max_batch: int = Field(default=32, ge=1, le=4096, description="Largest micro-batch, frames.")
    max_wait_ms: float = Field(
        default=2.0, ge=0.0, description="Longest wait to fill a micro-batch."
    )
    # --- load shedding: a frame that cannot be served soon is refused (503), not queued ----
    max_queued_frames: int = Field(
        default=4096, ge=1, description="Frames waiting for one model's inference, at most."
    )
    queue_deadline_ms: float = Field(
        default=1000.0, gt=0.0, description="Longest a frame may wait for inference (else 503)."
    )
    # --- sessions ---------------------------------------------------------------------------
    session_store: str = Field(default="memory", description="'memory' or a redis:// URL.")
    max_sessions: int = Field(
        default=10_000, ge=1, description="Live sessions of all keys together (then 503)."
    )
    max_sessions_per_key: int = Field(
        default=1_000, ge=1, description="Live sessions of one API key."
    )
    session_quota_policy: Literal["evict", "refuse"] = Field(
        default="evict",
        description="A key at its session quota: 'evict' its own least recently used session, "
        "or 'refuse' the new one (429).",
    )
    session_idle_s: float = Field(default=3600.0, gt=0.0, description="Idle time before expiry, s.")
    # --- the session store as a dependency that can fail ------------------------------------
    redis_connect_timeout_s: float = Field(default=0.5, gt=0.0, description="Redis connect.")
    redis_socket_timeout_s: float = Field(default=0.5, gt=0.0, description="One Redis reply.")
    redis_pool_size: int = Field(default=128, ge=1, description="Redis connections per worker.")
    redis_pool_timeout_s: float = Field(
        default=1.0, gt=0.0, description="Wait for a free Redis connection, s."
    )
    redis_password_file: Path | None = Field(
        default=None,
        description="A file holding the Redis password (a Docker secret), instead of the URL.",
    )
    store_deadline_s: float = Field(
        default=1.2, gt=0.0, description="Longest one session-store call may take (else 503)."
    )
    # --- per-key rates and connections (per worker process) ---------------------------------
    frames_per_s_per_key: float = Field(
        default=500.0, gt=0.0, description="Sustained frames/s of one API key (token bucket)."
    )
    frame_burst_per_key: int = Field(
        default=1_024, ge=1, description="Frames one API key may send at once (bucket size)."
    )
    max_in_flight_per_key: int = Field(
        default=4,
        ge=1,
        description="Frame requests of one API key served at once while no other key is "
        "sending (then queued).",
    )
    max_in_flight_per_key_shared: int = Field(
        default=1,
        ge=1,
        description="Frame requests of one API key served at once while another key sent "
        "within the last second (then queued): a key's flood does not slow the others.",
    )
    max_waiting_per_key: int = Field(
        default=256, ge=0, description="Frame requests of one API key queued for a turn (then 429)."
    )
    sessions_per_s_per_key: float = Field(
        default=10.0, gt=0.0, description="Sustained session creations/s of one API key."
    )
    session_burst_per_key: int = Field(
        default=100, ge=1, description="Session creations one API key may make at once."
    )
    refusal_hold_s: float = Field(
        default=0.5,
        ge=0.0,
        le=1.0,
        description="A key over its rate gets its 429 after this long (0: at once), so a client "
        "resending as fast as it is answered makes few refusals a second.",
    )
    max_held_refusals_per_key: int = Field(
        default=32, ge=0, description="Refusals of one API key held at once (later ones: at once)."
    )
    stream_opens_per_s_per_key: float = Field(
        default=10.0,
        gt=0.0,
        description="Sustained /stream handshakes/s of one API key: a robot keeps its socket "
        "open, and a client reconnecting in a loop costs a handshake every time.",
    )
    stream_open_burst_per_key: int = Field(
        default=64, ge=1, description="/stream handshakes one API key may make at once."
    )
    max_feeds_per_key: int = Field(default=4, ge=1, description="Open /live feeds of one key.")
    max_feeds: int = Field(default=64, ge=1, description="Open /live feeds in all.")
    max_streams_per_key: int = Field(default=64, ge=1, description="/stream sockets of one key.")
    max_streams: int = Field(default=1_024, ge=1, description="/stream sockets in all.")
    # --- the live feed ----------------------------------------------------------------------
    live_min_interval_s: float = Field(
        default=0.1, gt=0.0, description="Shortest interval between two polls of a feed, s."
    )
    live_max_limit: int = Field(default=200, ge=1, description="Most sessions one feed shows.")
    live_max_lifetime_s: float = Field(
        default=3600.0, gt=0.0, description="A feed ends after this long (the page reconnects)."
    )
    # --- request bodies and connections -----------------------------------------------------
    max_body_bytes: int = Field(
        default=8 * 1024 * 1024, ge=1024, description="Largest /locate/batch body."
    )
    max_frame_body_bytes: int = Field(
        default=512 * 1024, ge=1024, description="Largest /locate body (one frame)."
    )
    max_small_body_bytes: int = Field(
        default=64 * 1024, ge=1024, description="Largest body of every other route."
    )
    max_batch_frames: int = Field(default=1024, ge=1, description="Most frames in /locate/batch.")
    limit_concurrency: int = Field(
        default=2_048, ge=1, description="Open connections per worker before uvicorn answers 503."
    )
    header_timeout_s: float = Field(
        default=10.0, gt=0.0, description="Longest a request's head or body may take to arrive."
    )
    keep_alive_s: float = Field(default=5.0, gt=0.0, description="Idle keep-alive, s.")
    # --- API keys ---------------------------------------------------------------------------
    api_keys: list[str] = Field(
        default_factory=list,
        description="Accepted X-API-Key values, each 'KEY' or 'ID:KEY' (the ID owns the "
        "sessions, so a key can be rotated); empty with no file = no auth.",
    )
    api_keys_file: Path | None = Field(
        default=None, description="A file of API keys, one 'ID:KEY' (or 'KEY') a line."
    )
    admin_keys: list[str] = Field(
        default_factory=list,
        description="Operators' X-API-Key values for the admin routes (POST "
        "/admin/models/reload), each 'KEY' or 'ID:KEY'; none with no file = the routes are off.",
    )
    admin_keys_file: Path | None = Field(
        default=None, description="A file of admin keys, one 'ID:KEY' (or 'KEY') a line."
    )
    direct_routes: bool = Field(
        default=True,
        description="Serve /locate and /locate/batch ahead of FastAPI's request handler (the same "
        "answers, faster); false sends them through FastAPI like every other route.",
    )
    log_level: Literal["debug", "info", "warning", "error"] = "info"
    access_log: bool = Field(default=False, description="Log every request (structured).")
