"""The app's OpenAPI schema, and ``openapi.yaml`` at the repository root that is generated from it.

``/locate`` and ``/locate/batch`` parse their bodies themselves (three content types), so their
request models are added to the components here. Regenerate the committed file with
``hynn openapi`` (or ``python -m service.openapi``); ``--check`` fails when it has drifted.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from fastapi import FastAPI
from fastapi.openapi.utils import get_openapi
from pydantic.json_schema import models_json_schema

from service.cli import add_openapi_arguments
from service.schemas import LocateBatchRequest, LocateRequest

REF_TEMPLATE = "#/components/schemas/{model}"


def openapi_schema(app: FastAPI) -> dict[str, Any]:
    """FastAPI's schema plus the models of the self-parsed bodies (cached on the app)."""
    if app.openapi_schema is not None:
        return app.openapi_schema
    schema = get_openapi(
        title=app.title,
        version=app.version,
        summary=app.summary,
        description=app.description,
        routes=app.routes,
    )
    _, extra = models_json_schema(
        [(LocateRequest, "validation"), (LocateBatchRequest, "validation")],
        ref_template=REF_TEMPLATE,
    )
    components = schema.setdefault("components", {}).setdefault("schemas", {})
    for name, body in extra.get("$defs", {}).items():
        components.setdefault(name, body)
    app.openapi_schema = schema
    return schema


def render() -> str:
    """The YAML text of the schema of an app with default settings (no models needed)."""
    import yaml

    from service.app import create_app
    from service.sessions import MemorySessionStore

    app = create_app(store=MemorySessionStore())
    return yaml.safe_dump(app.openapi(), sort_keys=False, allow_unicode=True, width=100)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="hynn openapi",
        description="Write (or check) the service's openapi.yaml.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    add_openapi_arguments(parser)
    return run(parser.parse_args(argv))


def run(args: argparse.Namespace) -> int:
    text = render()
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


if __name__ == "__main__":
    sys.exit(main())
