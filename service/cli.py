"""``hynn serve`` and ``hynn openapi``; argparse only at import time (heavy imports in handlers)."""

from __future__ import annotations

import argparse
import math
import os
import shutil
import sys
import tempfile
from pathlib import Path

_HELP = argparse.ArgumentDefaultsHelpFormatter

#: ``hynn serve``'s flags that set a setting: the flag's dest -> its field of
#: :class:`service.settings.Settings`, whose ``HYNN_*`` variable, default and description are
#: the one home of each (a flag left out falls back to the variable, then to the default).
_SETTING_FLAGS = {
    "models": "models",
    "session_store": "session_store",
    "variant": "variant",
    "max_batch": "max_batch",
    "max_wait_ms": "max_wait_ms",
    "threads": "intra_op_threads",
    "api_keys_file": "api_keys_file",
    "admin_keys_file": "admin_keys_file",
    "log_level": "log_level",
}
#: Switches: the flag's dest -> (the field, the value the switch gives it).
_SWITCHES = {"no_batching": ("batching", False), "access_log": ("access_log", True)}


class _SettingsHelp(argparse.ArgumentDefaultsHelpFormatter):
    """A setting flag's help ends with its variable and default, read from ``Settings`` when
    the help is shown (so that building the parser imports no pydantic)."""

    def _get_help_string(self, action: argparse.Action) -> str | None:
        field = _SETTING_FLAGS.get(action.dest) or _SWITCHES.get(action.dest, ("",))[0]
        if not field:
            return super()._get_help_string(action)
        from service.settings import ENV_PREFIX, Settings

        info = Settings.model_fields[field]
        default = info.get_default(call_default_factory=True)
        shown = (
            "none"
            if default is None
            else str(default).lower()
            if isinstance(default, bool)
            else default
        )
        return f"{action.help} ({ENV_PREFIX}{field.upper()}; default {shown})"


def register(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    serve = subparsers.add_parser(
        "serve",
        help="run the localisation service (FastAPI on uvicorn, ONNX Runtime)",
        description="Serve /locate over HTTP. Flags override HYNN_* environment variables; "
        "every setting has one (docs/deployment.md).",
        formatter_class=_SettingsHelp,
    )
    serve.add_argument("--models", type=Path, help="directory of model bundles, or one bundle")
    serve.add_argument("--host", default="127.0.0.1", help="address to bind")
    serve.add_argument("--port", type=int, default=8000, help="TCP port")
    serve.add_argument(
        "--workers", type=int, default=1, help="uvicorn worker processes (>1 needs Redis)"
    )
    serve.add_argument(
        "--session-store",
        help="'memory' or a redis:// URL shared by workers and replicas",
    )
    serve.add_argument("--variant", choices=("fp32", "int8"), help="ONNX variant")
    serve.add_argument(
        "--no-batching", action="store_true", help="run every request alone (no micro-batching)"
    )
    serve.add_argument("--max-batch", type=int, help="largest micro-batch, frames")
    serve.add_argument("--max-wait-ms", type=float, help="longest wait to fill a micro-batch, ms")
    serve.add_argument("--threads", type=int, help="ONNX Runtime intra-op threads")
    serve.add_argument(
        "--api-keys-file",
        type=Path,
        help="file of accepted X-API-Key values, one 'ID:KEY' (or 'KEY') a line, '#' comments "
        "(or HYNN_API_KEYS: a JSON list; neither: no auth)",
    )
    serve.add_argument(
        "--admin-keys-file",
        type=Path,
        help="file of operators' X-API-Key values for POST /admin/models/reload, lines as in "
        "--api-keys-file (or HYNN_ADMIN_KEYS; neither: the admin routes answer 403)",
    )
    # Keys on the command line are visible to every local user (ps, /proc): refused, and named
    # exactly so that argparse does not take it for an abbreviation of --api-keys-file.
    serve.add_argument("--api-key", action="append", default=None, help=argparse.SUPPRESS)
    serve.add_argument(
        "--log-level",
        choices=("debug", "info", "warning", "error"),
        help="level of the JSON-lines logs",
    )
    serve.add_argument("--access-log", action="store_true", help="log every request (JSON)")
    serve.set_defaults(func=serve_command)

    openapi = subparsers.add_parser(
        "openapi",
        help="write or check openapi.yaml (the service's generated schema)",
        formatter_class=_HELP,
    )
    _add_openapi_arguments(openapi)
    openapi.set_defaults(func=openapi_command)


def _add_openapi_arguments(parser: argparse.ArgumentParser) -> None:
    root = Path(__file__).resolve().parents[1]
    parser.add_argument("--out", type=Path, default=root / "openapi.yaml", help="file to write")
    parser.add_argument(
        "--check", action="store_true", help="do not write; exit 1 when the file has drifted"
    )


def _fail(message: str) -> int:
    print(f"hynn serve: error: {message}", file=sys.stderr)
    return 2


def serve_command(args: argparse.Namespace) -> int:
    from service.settings import ENV_PREFIX, Settings

    def env(field: str) -> str:
        """The setting's variable, else its default (checked here, before any worker starts)."""
        default = Settings.model_fields[field].get_default(call_default_factory=True)
        return os.environ.get(f"{ENV_PREFIX}{field.upper()}", str(default))

    store = args.session_store or env("session_store")
    models = args.models or Path(env("models"))
    if args.workers < 1:
        return _fail("--workers must be at least 1")
    if args.workers > 1 and not store.startswith(("redis://", "rediss://", "unix://")):
        return _fail(
            "--workers > 1 needs a shared session store: --session-store redis://HOST:PORT"
        )
    if not models.exists():
        return _fail(f"models directory {models} does not exist")
    if not 0 < args.port < 65536:
        return _fail(f"--port {args.port} is not a TCP port")
    if args.api_key:
        return _fail(
            "--api-key is gone: keys on the command line are visible to every local user; "
            "list them in a file (--api-keys-file, HYNN_API_KEYS_FILE) or in HYNN_API_KEYS"
        )
    values = {field: getattr(args, dest) for dest, field in _SETTING_FLAGS.items()}
    values.update({f: v for dest, (f, v) in _SWITCHES.items() if getattr(args, dest)})
    values.update(models=models.resolve(), session_store=store)
    for dest in ("api_keys_file", "admin_keys_file"):
        if getattr(args, dest) is not None:
            values[dest] = getattr(args, dest).resolve()
    # worker processes build their Settings from the environment
    os.environ.update(
        {
            f"{ENV_PREFIX}{field.upper()}": str(v).lower() if isinstance(v, bool) else str(v)
            for field, v in values.items()
            if v is not None
        }
    )
    folder = _replica_folder(args.workers)  # before prometheus_client is imported
    try:
        return _run(args)
    finally:
        if folder is not None:
            shutil.rmtree(folder, ignore_errors=True)


def _replica_folder(workers: int) -> Path | None:
    """A fresh private folder for the replica's workers (:mod:`service.replica`) when there are
    several, named in the environment they inherit; none for one worker."""
    from service.replica import MULTIPROC_ENV

    if workers == 1:
        os.environ.pop(MULTIPROC_ENV, None)
        return None
    folder = Path(tempfile.mkdtemp(prefix="hynn-workers-"))
    os.environ[MULTIPROC_ENV] = str(folder)
    return folder


def _run(args: argparse.Namespace) -> int:
    """Start uvicorn with the settings the environment now holds."""
    import uvicorn
    from pydantic import ValidationError

    from service.api import connections, stream
    from service.api.deps import ApiKeys, ApiKeysError
    from service.logs import log_config
    from service.settings import Settings

    try:
        settings = Settings()
        ApiKeys.from_settings(settings)  # a bad keys file stops here, not in every worker
        ApiKeys.admin_from_settings(settings)
    except (ValidationError, ApiKeysError) as exc:
        return _fail(str(exc))
    uvicorn.run(
        "service.app:create_app_from_env",
        factory=True,
        host=args.host,
        port=args.port,
        workers=args.workers,
        log_config=log_config(settings.log_level),
        access_log=False,
        timeout_graceful_shutdown=5,
        http=connections.PROTOCOL,  # a deadline on each request's head and body
        limit_concurrency=settings.limit_concurrency,
        timeout_keep_alive=max(1, math.ceil(settings.keep_alive_s)),  # uvicorn: whole seconds
        ws_max_size=stream.WS_MAX_SIZE,
        ws_max_queue=stream.WS_MAX_QUEUE,
        ws_per_message_deflate=stream.WS_PER_MESSAGE_DEFLATE,
    )
    return 0


def render_openapi() -> str:
    """The YAML text of the schema of an app with default settings (no models needed)."""
    import yaml

    from service.app import create_app
    from service.store.memory import MemorySessionStore

    app = create_app(store=MemorySessionStore())
    return yaml.safe_dump(app.openapi(), sort_keys=False, allow_unicode=True, width=100)


def openapi_command(args: argparse.Namespace) -> int:
    try:
        text = render_openapi()
    except ModuleNotFoundError as exc:
        if exc.name != "yaml":
            raise
        return _fail("hynn openapi writes YAML: install the dev extra (pip install -e '.[dev]')")
    out: Path = args.out
    if args.check:
        if not out.is_file() or out.read_text() != text:
            print(f"{out} is out of date: run `hynn openapi`", file=sys.stderr)
            return 1
        print(f"{out} is up to date")
        return 0
    out.write_text(text)
    print(f"wrote {out}")
    return 0


def main(argv: list[str] | None = None) -> int:
    """``python -m service.cli serve|openapi ...``: the service's commands without ``hynn``."""
    parser = argparse.ArgumentParser(prog="python -m service.cli", formatter_class=_HELP)
    register(parser.add_subparsers(dest="command", metavar="COMMAND", required=True))
    args = parser.parse_args(argv)
    return int(args.func(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
