"""Service configuration: flags of ``hynn serve`` and ``HYNN_*`` environment variables.

Worker processes of ``uvicorn --workers N`` are separate interpreters, so the CLI hands its flags
to them through the environment and every worker builds the same :class:`Settings`.
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal

from pydantic import Field
from pydantic_settings import BaseSettings, SettingsConfigDict

ENV_PREFIX = "HYNN_"


class Settings(BaseSettings):
    """Everything the app reads at start-up (``HYNN_<FIELD>`` in the environment)."""

    model_config = SettingsConfigDict(env_prefix=ENV_PREFIX, extra="ignore")

    models: Path = Field(
        default=Path("models"), description="Directory of bundles (or one bundle)."
    )
    variant: Literal["fp32", "int8"] = Field(default="fp32", description="ONNX variant to serve.")
    intra_op_threads: int = Field(default=2, ge=1, description="ONNX Runtime intra-op threads.")
    batching: bool = Field(default=True, description="Micro-batch concurrent requests per model.")
    max_batch: int = Field(default=32, ge=1, le=4096, description="Largest micro-batch, frames.")
    max_wait_ms: float = Field(
        default=2.0, ge=0.0, description="Longest wait to fill a micro-batch."
    )
    session_store: str = Field(default="memory", description="'memory' or a redis:// URL.")
    max_sessions: int = Field(default=10_000, ge=1, description="Live sessions kept (LRU beyond).")
    session_idle_s: float = Field(default=3600.0, gt=0.0, description="Idle time before expiry, s.")
    max_body_bytes: int = Field(
        default=8 * 1024 * 1024, ge=1024, description="Largest request body."
    )
    max_batch_frames: int = Field(default=1024, ge=1, description="Most frames in /locate/batch.")
    api_keys: list[str] = Field(
        default_factory=list, description="Accepted X-API-Key values; empty = no auth."
    )
    direct_routes: bool = Field(
        default=True,
        description="Serve /locate and /locate/batch ahead of FastAPI's request handler (the same "
        "answers, faster); false sends them through FastAPI like every other route.",
    )
    log_level: Literal["debug", "info", "warning", "error"] = "info"
    access_log: bool = Field(default=False, description="Log every request (structured).")
