"""Bundles into the registry: every bundle at start-up, and on a reload the new or changed ones,
each verified before it serves (its files' checksums, then a probe frame through each graph).

A reload rescans the models folder (``HYNN_MODELS``; never a path from a request). For each
bundle in it: a version already current is left as it is, a loaded one is made current again
(a rollback, nothing loaded), and a new one is loaded, verified, warmed up and then made current
in one assignment (:meth:`ModelRegistry.install`). A bundle that fails changes nothing, and a
model whose folder is gone stays served (a restart drops it). The folder holds one bundle per
model id; a second one of the same id is refused, as at start-up.
"""

from __future__ import annotations

import asyncio
import logging
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Literal

from csi.bundle import BundleError, BundleManifest
from service.inference.batcher import InferenceObserver, MicroBatcher
from service.inference.model import Model, bundle_version, discover_bundles
from service.inference.registry import ModelRegistry, Served
from service.settings import Settings

log = logging.getLogger("service.inference.loading")

Outcome = Literal["loaded", "current", "unchanged", "failed"]


@dataclass(frozen=True)
class BundleResult:
    """What a reload did with one bundle folder."""

    bundle: str  # the folder's name
    model_id: str | None
    version: str | None
    outcome: Outcome
    detail: str | None = None

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


class Loader:
    """Loads bundles into ``registry`` with the settings' variant, threads and batching."""

    def __init__(
        self,
        registry: ModelRegistry,
        settings: Settings,
        observer: InferenceObserver | None = None,
        in_flight: Callable[[], int] | None = None,
    ) -> None:
        self.registry = registry
        self.settings = settings
        self.observer = observer
        self.in_flight = in_flight
        self.lock = asyncio.Lock()  # one reload at a time

    async def load(self, path: Path) -> Served:
        """Load and verify one bundle (in threads: ONNX Runtime blocks) and start its batcher;
        it serves nothing until it is installed."""
        s = self.settings
        model = await asyncio.to_thread(
            Model.load, path, s.variant, s.intra_op_threads, s.intra_op_spinning
        )
        loop = asyncio.get_running_loop()
        try:
            await loop.run_in_executor(model.executor, model.probe)
            await loop.run_in_executor(model.executor, model.warm_up)
        except BaseException:
            model.executor.shutdown(wait=False)
            raise
        batcher = MicroBatcher(
            model,
            max_batch=s.max_batch,
            max_wait_s=s.max_wait_ms / 1000.0,
            enabled=s.batching,
            observer=self.observer,
            in_flight=self.in_flight,
            max_queued_frames=s.max_queued_frames,
            deadline_s=s.queue_deadline_ms / 1000.0,
        )
        batcher.start()
        return Served(model, batcher)

    async def load_all(self) -> None:
        """Start-up: every bundle of the folder, or :class:`BundleError` at the first that fails
        (a model served so far stays loaded)."""
        async with self.lock:  # a reload waits for it
            paths = discover_bundles(self.settings.models)
            if not paths:
                raise BundleError(f"no model bundles under {self.settings.models}")
            for path in paths:
                served = await self.load(path)
                if self.registry.get(served.model_id) is not None:
                    await self.retire(served)
                    raise BundleError(f"two bundles have the model id {served.model_id!r}")
                self.registry.install(served)
                log.info("model loaded", extra=_fields(served))

    async def reload(self) -> list[BundleResult]:
        """Rescan the folder and serve what changed in it (see the module's docstring)."""
        async with self.lock:
            found = await asyncio.to_thread(_scan, self.settings.models)
            results = []
            for path, model_id, version, error in found:
                if error is not None:
                    results.append(BundleResult(path.name, model_id, version, "failed", error))
                else:
                    assert model_id is not None and version is not None
                    results.append(await self._one(path, model_id, version))
            return results

    async def _one(self, path: Path, model_id: str, version: str) -> BundleResult:
        current = self.registry.get(model_id)
        if current is not None and current.version == version:
            return BundleResult(path.name, model_id, version, "unchanged")
        if self.registry.get(model_id, version) is not None:
            self.registry.point(model_id, version)
            log.info("model version current again", extra={"model": model_id, "version": version})
            return BundleResult(path.name, model_id, version, "current")
        try:
            served = await self.load(path)
        except Exception as exc:  # a bundle's checks, or ONNX Runtime refusing its graph
            detail = str(exc) if isinstance(exc, BundleError) else f"{type(exc).__name__}: {exc}"
            log.warning("bundle refused", extra={"path": str(path), "error": detail})
            return BundleResult(path.name, model_id, version, "failed", detail)
        if served.model_id != model_id or self.registry.get(model_id, served.version):
            await self.retire(served)  # the folder changed while it was read
            detail = "the bundle changed while it was loaded; reload again"
            return BundleResult(path.name, model_id, version, "failed", detail)
        for old in self.registry.install(served):
            await self.retire(old)
        log.info("model version loaded and current", extra=_fields(served))
        return BundleResult(path.name, model_id, served.version, "loaded")

    async def retire(self, served: Served) -> None:
        """Stop a version the registry no longer hands out, once the frames it admitted before
        are answered (they have a deadline, so this waits a bounded time)."""
        deadline = time.monotonic() + 2 * self.settings.queue_deadline_ms / 1000.0 + 1.0
        while served.batcher.pending and time.monotonic() < deadline:
            await asyncio.sleep(0.02)
        await served.batcher.stop()
        served.model.executor.shutdown(wait=False)
        log.info("model version retired", extra=_fields(served))

    async def close(self) -> None:
        for served in self.registry.loaded():
            await served.batcher.stop()
            served.model.executor.shutdown(wait=False)


def _fields(served: Served) -> dict[str, str]:
    m = served.model
    return {"model": m.model_id, "version": m.version, "variant": m.variant, "path": str(m.path)}


def _scan(models: Path) -> list[tuple[Path, str | None, str | None, str | None]]:
    """Each bundle folder with its model id, its version and why it cannot serve (or None);
    reads the manifests only (loading verifies the files)."""
    rows: list[tuple[Path, str | None, str | None, str | None]] = []
    try:
        paths = discover_bundles(models)
    except BundleError as exc:
        return [(models, None, None, str(exc))]
    for path in paths:
        try:
            manifest = BundleManifest.load(path, verify=False)
            rows.append((path, manifest.model_id, bundle_version(path), None))
        except (BundleError, OSError) as exc:
            rows.append((path, None, None, str(exc)))
    by_id: dict[str, list[str]] = {}
    for path, model_id, _, error in rows:
        if model_id is not None and error is None:
            by_id.setdefault(model_id, []).append(path.name)
    return [
        (path, model_id, version, _duplicate(model_id, by_id[model_id]))
        if error is None and model_id is not None and len(by_id[model_id]) > 1
        else (path, model_id, version, error)
        for path, model_id, version, error in rows
    ]


def _duplicate(model_id: str, folders: list[str]) -> str:
    return (
        f"{len(folders)} bundles have the model id {model_id!r} ({', '.join(folders)}): the "
        "models folder holds one bundle per model id; replace the old one with the new"
    )
