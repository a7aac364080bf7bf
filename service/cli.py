"""``hynn serve`` and ``hynn openapi``; argparse only at import time (heavy imports in handlers)."""

from __future__ import annotations

import argparse
import math
import os
import sys
from pathlib import Path

_HELP = argparse.ArgumentDefaultsHelpFormatter


def register(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    serve = subparsers.add_parser(
        "serve",
        help="run the localisation service (FastAPI on uvicorn, ONNX Runtime)",
        description="Serve /locate over HTTP. Flags override HYNN_* environment variables.",
        formatter_class=_HELP,
    )
    # Options left out fall back to HYNN_* variables, then to service.settings' defaults.
    serve.add_argument(
        "--models",
        type=Path,
        default=None,
        help="directory of model bundles, or one bundle (HYNN_MODELS; else ./models)",
    )
    serve.add_argument("--host", default="127.0.0.1", help="address to bind")
    serve.add_argument("--port", type=int, default=8000, help="TCP port")
    serve.add_argument(
        "--workers", type=int, default=1, help="uvicorn worker processes (>1 needs Redis)"
    )
    serve.add_argument(
        "--session-store",
        default=None,
        help="'memory' or a redis:// URL shared by workers and replicas (HYNN_SESSION_STORE; "
        "else memory)",
    )
    serve.add_argument(
        "--variant", choices=("fp32", "int8"), default=None, help="ONNX variant (else fp32)"
    )
    serve.add_argument(
        "--no-batching", action="store_true", help="run every request alone (no micro-batching)"
    )
    serve.add_argument(
        "--max-batch", type=int, default=None, help="largest micro-batch, frames (else 32)"
    )
    serve.add_argument(
        "--max-wait-ms",
        type=float,
        default=None,
        help="longest wait to fill a micro-batch, ms (else 2)",
    )
    serve.add_argument(
        "--threads", type=int, default=None, help="ONNX Runtime intra-op threads (else 2)"
    )
    serve.add_argument(
        "--api-keys-file",
        type=Path,
        default=None,
        help="file of accepted X-API-Key values, one 'ID:KEY' (or 'KEY') a line, '#' comments "
        "(HYNN_API_KEYS_FILE; HYNN_API_KEYS: a JSON list; neither: no auth)",
    )
    # Keys on the command line are visible to every local user (ps, /proc): refused, and named
    # exactly so that argparse does not take it for an abbreviation of --api-keys-file.
    serve.add_argument("--api-key", action="append", default=None, help=argparse.SUPPRESS)
    serve.add_argument(
        "--log-level",
        choices=("debug", "info", "warning", "error"),
        default=None,
        help="level of the JSON-lines logs (else info)",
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
    store = args.session_store or os.environ.get("HYNN_SESSION_STORE", "memory")
    models = args.models or Path(os.environ.get("HYNN_MODELS", "models"))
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
    flags = {
        "HYNN_MODELS": str(models.resolve()),
        "HYNN_SESSION_STORE": store,
        "HYNN_VARIANT": args.variant,
        "HYNN_BATCHING": "false" if args.no_batching else None,
        "HYNN_MAX_BATCH": args.max_batch,
        "HYNN_MAX_WAIT_MS": args.max_wait_ms,
        "HYNN_INTRA_OP_THREADS": args.threads,
        "HYNN_LOG_LEVEL": args.log_level,
        "HYNN_ACCESS_LOG": "true" if args.access_log else None,
        "HYNN_API_KEYS_FILE": str(args.api_keys_file.resolve()) if args.api_keys_file else None,
    }
    # worker processes build their Settings from the environment
    os.environ.update({k: str(v) for k, v in flags.items() if v is not None})

    import uvicorn
    from pydantic import ValidationError

    from service.api import connections, stream
    from service.api.deps import ApiKeys, ApiKeysError
    from service.observability import log_config
    from service.settings import Settings

    try:
        settings = Settings()
        ApiKeys.from_settings(settings)  # a bad keys file stops here, not in every worker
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
