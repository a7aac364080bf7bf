"""The served models: every loaded version of each model, the alias naming its current one, and
the swap that points the alias at another version (docs/decisions/005-model-versions.md).

A model is named ``ula-8`` (an alias of its current version) or ``ula-8@<version>`` (that version,
while it is loaded). The registry keeps the last ``keep`` versions of each model to have been
current: a further one retires the oldest of them. Besides those, each model may hold one spare:
a version loaded because a request named it (a session started on a replica that has it), not
current until a reload makes it so; a further spare replaces it. Every change is one assignment
of a new table, made on the event loop, and a lookup reads the table once, so a request sees the
registry before a swap or after it, never half of one.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from service.inference.batcher import MicroBatcher
from service.inference.model import VERSION_SEP, Model


@dataclass(frozen=True)
class Served:
    """One loaded version of a model and the micro-batcher in front of it."""

    model: Model
    batcher: MicroBatcher

    @property
    def model_id(self) -> str:
        return self.model.model_id

    @property
    def version(self) -> str:
        return self.model.version

    @property
    def name(self) -> str:
        return self.model.name


class UnknownModel(LookupError):
    """No loaded model, or no loaded version of it, of that name (HTTP 404)."""

    def __str__(self) -> str:
        return str(self.args[0])


class RetiredVersion(LookupError):
    """A session's version is loaded no more (HTTP 409: a reset moves it to the current one)."""

    def __init__(self, name: str, current: str) -> None:
        super().__init__(name, current)
        self.name, self.current = name, current

    def __str__(self) -> str:
        return (
            f"the session's model {self.name} is not served any more (retired by newer versions, "
            f"or not loaded on this server); the current version is {self.current}"
        )


@dataclass(frozen=True)
class _Table:
    current: dict[str, Served] = field(default_factory=dict)  # model id -> its current version
    #: model id -> version -> served, the least recently current first.
    versions: dict[str, dict[str, Served]] = field(default_factory=dict)
    spare: dict[str, Served] = field(default_factory=dict)  # model id -> loaded, never current


def split_name(name: str) -> tuple[str, str | None]:
    """``ula-8@v`` -> (``ula-8``, ``v``); ``ula-8`` -> (``ula-8``, None)."""
    model_id, sep, version = name.partition(VERSION_SEP)
    return model_id, (version if sep else None)


class ModelRegistry:
    """Which versions of which models are loaded, and which version each model's alias names."""

    def __init__(self, keep: int = 2) -> None:
        if keep < 1:
            raise ValueError("keep at least the current version")
        self.keep = keep
        self._table = _Table()

    def __len__(self) -> int:
        return len(self._table.current)

    def ids(self) -> list[str]:
        return sorted(self._table.current)

    def current(self) -> list[Served]:
        """Each model's current version, by model id."""
        table = self._table
        return [table.current[k] for k in sorted(table.current)]

    def loaded(self) -> list[Served]:
        """Every loaded version, by model id, the least recently current first (a spare
        last)."""
        table, out = self._table, list[Served]()
        for k in sorted(table.versions.keys() | table.spare.keys()):
            out += table.versions.get(k, {}).values()
            if k in table.spare:
                out.append(table.spare[k])
        return out

    def is_current(self, served: Served) -> bool:
        return self._table.current.get(served.model_id) is served

    def get(self, model_id: str, version: str | None = None) -> Served | None:
        """That version (None: the current one), or None when it is not loaded."""
        table = self._table
        if version is None:
            return table.current.get(model_id)
        found = table.versions.get(model_id, {}).get(version)
        if found is None and (spare := table.spare.get(model_id)) and spare.version == version:
            return spare
        return found

    def spare(self, model_id: str) -> Served | None:
        """The model's version loaded on a request and not yet current, if any."""
        return self._table.spare.get(model_id)

    def find(self, name: str) -> Served:
        """The model a request names: ``id`` (its current version) or ``id@version``."""
        model_id, version = split_name(name)
        found = self.get(model_id, version)
        if found is None:
            known = [s.name for s in self.loaded()]
            what = "model" if version is None or model_id not in self._table.current else "version"
            raise UnknownModel(
                f"unknown {what} {name!r}; loaded: {known} (an id names its current)"
            )
        return found

    def pinned(self, model_id: str, version: str | None) -> Served:
        """A session's model: the version it is pinned to (None, a session stored before
        versions: the current one); :class:`RetiredVersion` when that version is gone."""
        found = self.get(model_id, version)
        if found is not None:
            return found
        current = self._table.current.get(model_id)
        if current is None:
            raise UnknownModel(f"the session's model {model_id!r} is not loaded")
        raise RetiredVersion(f"{model_id}{VERSION_SEP}{version}", current.name)

    def install(self, served: Served) -> list[Served]:
        """Make a newly loaded version its model's current one (one assignment); returns the
        versions this retires, for the caller to stop once their last frames are answered."""
        table, model_id = self._table, served.model_id
        versions = dict(table.versions.get(model_id, {}))
        versions.pop(served.version, None)
        versions[served.version] = served
        retired = list(versions.values())[: max(0, len(versions) - self.keep)]
        for old in retired:
            del versions[old.version]
        spare = {k: v for k, v in table.spare.items() if not (k == model_id and v is served)}
        self._table = _Table(
            {**table.current, model_id: served}, {**table.versions, model_id: versions}, spare
        )
        return retired

    def add(self, served: Served) -> Served | None:
        """Hold a newly loaded version as its model's spare, without making it current (one
        assignment); returns the spare it replaces, for the caller to stop."""
        table = self._table
        before = table.spare.get(served.model_id)
        self._table = _Table(
            table.current, table.versions, {**table.spare, served.model_id: served}
        )
        return before

    def point(self, model_id: str, version: str) -> Served:
        """Make a loaded version current again (a rollback: nothing to load)."""
        served = self.get(model_id, version)
        if served is None:
            raise UnknownModel(f"{model_id}{VERSION_SEP}{version} is not loaded")
        retired = self.install(served)
        assert not retired  # the same versions, in another order
        return served
