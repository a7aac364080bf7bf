"""``hynn serve``'s flags: each names its setting's HYNN_* variable and default (read from
``Settings``, their one home) and reaches the workers through that variable."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import pytest

from hynn.cli import build_parser
from service.cli import _SETTING_FLAGS, serve_command
from service.settings import Settings


def test_the_help_gives_each_settings_variable_and_default(capsys: pytest.CaptureFixture[str]):
    with pytest.raises(SystemExit):
        build_parser().parse_args(["serve", "--help"])
    text = " ".join(capsys.readouterr().out.split())  # argparse wraps lines
    defaults = Settings.model_construct()
    for field in (*_SETTING_FLAGS.values(), "batching", "access_log"):
        value = getattr(defaults, field)
        shown = (
            "none" if value is None else str(value).lower() if isinstance(value, bool) else value
        )
        assert f"(HYNN_{field.upper()}; default {shown})" in text, field


def test_flags_reach_the_workers_settings(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path, models_dir: Path
) -> None:
    environ = {k: v for k, v in os.environ.items() if not k.startswith("HYNN_")}
    monkeypatch.setattr(os, "environ", environ)
    ran: dict[str, Any] = {}
    monkeypatch.setattr("uvicorn.run", lambda *a, **kw: ran.update(kw))
    argv = ["serve", "--models", str(models_dir), "--max-batch", "7", "--no-batching"]
    argv += ["--threads", "1", "--log-level", "debug", "--access-log", "--port", "8123"]
    assert serve_command(build_parser().parse_args(argv)) == 0
    assert ran["port"] == 8123
    s = Settings()  # as a worker builds it, from the environment
    assert (s.models, s.max_batch, s.batching) == (models_dir.resolve(), 7, False)
    assert (s.intra_op_threads, s.log_level, s.access_log) == (1, "debug", True)
    assert s.session_store == "memory" and s.variant == "fp32"  # flags left out: the defaults
    assert "HYNN_VARIANT" not in environ
