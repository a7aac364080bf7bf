"""Bundles into the registry: every bundle at start-up, and on a reload the new or changed ones,
each verified before it serves (its files' checksums, then a probe frame through each graph).

A reload rescans the models folder (``HYNN_MODELS``; never a path from a request). For each
bundle in it: a version already current is left as it is, a loaded one is made current again
(a rollback, nothing loaded), and a new one is loaded, verified, warmed up and then made current
in one assignment (:meth:`ModelRegistry.install`). A bundle that fails changes nothing, and a
model whose folder is gone stays served (a restart drops it). The folder holds one bundle per
model id; a second one of the same id is refused, as at start-up.

A request for a version this server has not loaded (a session started on a replica that has
reloaded, sent to one that has not yet) is a miss: when the folder holds that version it is
loaded and verified the same way, under the same lock, and held as the model's spare (served,
not current: this server's own reload makes it current). Concurrent misses for one version wait
for one load, and misses read the folder at most once a second (:attr:`Loader.rescan_interval_s`)
and look in that reading meanwhile, so requests naming a version that is nowhere cost no scans.

Previous versions go in the folder's hidden ``.previous`` folder: ``MODELS/.previous/<name>/`` is
an older bundle, or a folder of older bundles (a former models folder, such as the previous
image's ``/models``), of the same model ids, any number of versions each. A miss looks there after
the folder's own bundles; nothing else does (start-up and a reload skip hidden folders), so such
a version serves a session pinned to it, as the spare, and is never current.
"""

from __future__ import annotations

import asyncio
import logging
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Literal

from csi.bundle import MANIFEST_FILE, BundleError, BundleManifest
from service.inference.batcher import InferenceObserver, MicroBatcher
from service.inference.model import Model, bundle_version, discover_bundles
from service.inference.registry import ModelRegistry, Served, split_name
from service.replica import Published, ReplicaFolder, replica_folder
from service.settings import Settings

log = logging.getLogger("service.inference.loading")

Outcome = Literal["loaded", "current", "unchanged", "failed"]
#: A bundle folder as a scan reads it: its path, model id, version and why it cannot serve.
_Row = tuple[Path, str | None, str | None, str | None]
#: The models folder's folder of previous versions, which only misses read.
PREVIOUS = ".previous"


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

    #: The least time between two readings of the folder on misses, s.
    rescan_interval_s = 1.0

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
        self.lock = asyncio.Lock()  # one load at a time: start-up, a reload, a miss
        self._misses: dict[tuple[str, str], asyncio.Task[Served | None]] = {}
        self._read: tuple[float, asyncio.Future[list[_Row]]] | None = None  # misses' reading
        folder = replica_folder()
        #: The folder of the replica's workers (None: this worker is the server).
        self.replica = ReplicaFolder(folder) if folder is not None else None
        #: The replica's latest reload this worker has followed (0: none yet).
        self.generation = 0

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

    def publish(self) -> int:
        """Record this worker's reload for the replica's other workers to follow: its
        generation (:mod:`service.replica`)."""
        assert self.replica is not None
        self.generation = self.replica.publish([s.name for s in self.registry.current()])
        return self.generation

    async def follow(self, published: Published) -> tuple[list[BundleResult], list[str]]:
        """Follow a reload of another worker of the replica: rescan the folder as it did, then
        make current here each version it made current, where this worker has it loaded (the
        answering worker's versions are the replica's: a bundle that it refused and this one
        verified stays loaded, not current). Returns the rescan's results and the versions
        this worker could not make current."""
        results = await self.reload()
        missing = []
        async with self.lock:
            for name in published.current:
                model_id, version = split_name(name)
                current = self.registry.get(model_id)
                if current is not None and current.version == version:
                    continue
                served = self.registry.get(model_id, version) if version else None
                if served is None:
                    missing.append(name)
                    continue
                for old in self.registry.install(served):
                    await self.retire(old)
                log.info("model version current as the replica's", extra=_fields(served))
        self.generation = published.generation
        return results, missing

    async def _one(self, path: Path, model_id: str, version: str) -> BundleResult:
        current = self.registry.get(model_id)
        if current is not None and current.version == version:
            return BundleResult(path.name, model_id, version, "unchanged")
        spare = self.registry.spare(model_id)
        if spare is not None and spare.version == version:  # verified when a request loaded it
            for old in self.registry.install(spare):
                await self.retire(old)
            log.info("model version loaded and current", extra=_fields(spare))
            return BundleResult(path.name, model_id, version, "loaded")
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

    async def fetch(self, model_id: str, version: str) -> Served | None:
        """That version, loaded from the folder on a miss (see the module's docstring); None
        when the folder, as last read, does not hold it or it fails its checks."""
        found = self.registry.get(model_id, version)
        if found is not None:
            return found
        key = (model_id, version)
        miss = self._misses.get(key)
        if miss is None:
            rows = await self._folder()
            path = next((p for p, *row in rows if row == [model_id, version, None]), None)
            if path is None:
                return None
            miss = self._misses.get(key)  # another request's, started while the folder was read
            if miss is None:
                miss = asyncio.create_task(self._load_missing(path, model_id, version))
                self._misses[key] = miss
                miss.add_done_callback(lambda _: self._misses.pop(key, None))
        return await asyncio.shield(miss)  # a request that gives up leaves the load running

    async def _folder(self) -> list[_Row]:
        """The folder's bundles as read at most :attr:`rescan_interval_s` ago (the requests of
        that time share one reading)."""
        now = time.monotonic()
        if self._read is None or now - self._read[0] >= self.rescan_interval_s:
            reading = asyncio.ensure_future(
                asyncio.to_thread(_scan_for_misses, self.settings.models)
            )
            self._read = (now, reading)
        return await asyncio.shield(self._read[1])

    async def _load_missing(self, path: Path, model_id: str, version: str) -> Served | None:
        async with self.lock:
            found = self.registry.get(model_id, version)
            if found is not None:  # a reload loaded it meanwhile
                return found
            try:
                served = await self.load(path)
            except Exception as exc:  # as in a reload: the bundle's checks, or ONNX Runtime
                log.warning("bundle refused", extra={"path": str(path), "error": str(exc)})
                return None
            if served.model_id != model_id or served.version != version:
                await self.retire(served)  # the folder changed since it was read
                return None
            replaced = self.registry.add(served)
            log.info("model version loaded on a request, not current", extra=_fields(served))
            if replaced is not None:
                await self.retire(replaced)
            return served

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


def _scan(models: Path) -> list[_Row]:
    """Each bundle folder with its model id, its version and why it cannot serve (or None);
    reads the manifests only (loading verifies the files)."""
    try:
        paths = discover_bundles(models)
    except BundleError as exc:
        return [(models, None, None, str(exc))]
    rows = [_row(path) for path in paths]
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


def _scan_for_misses(models: Path) -> list[_Row]:
    """The folder's bundles as :func:`_scan` reads them, then those under ``.previous`` (any
    number of versions of a model id: no duplicate check there)."""
    rows = _scan(models)
    previous = models / PREVIOUS
    if (models / MANIFEST_FILE).is_file() or not previous.is_dir():
        return rows
    for folder in sorted(p for p in previous.iterdir() if p.is_dir()):
        try:
            paths = discover_bundles(folder)
        except BundleError:
            continue
        rows += [_row(path) for path in paths]
    return rows


def _row(path: Path) -> _Row:
    try:
        manifest = BundleManifest.load(path, verify=False)
        return (path, manifest.model_id, bundle_version(path), None)
    except (BundleError, OSError) as exc:
        return (path, None, None, str(exc))


def _duplicate(model_id: str, folders: list[str]) -> str:
    return (
        f"{len(folders)} bundles have the model id {model_id!r} ({', '.join(folders)}): the "
        "models folder holds one bundle per model id; replace the old one with the new"
    )
