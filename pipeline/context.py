"""What a stage's ``compute`` sees: its unit, dataset view, params, and read-only access to upstream stores."""
from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from pipeline.cache import GLOBAL_MEMBER, Cache
from pipeline.datasets import DatasetView
from pipeline.store import StoreReader


@dataclass
class Context:
    """The handle a stage computes through; it hides where stores live and how they are keyed."""

    dataset: DatasetView
    member: str | None
    params: Any
    _cache_root: Path
    _deps: dict[str, dict[str, tuple[Any, str]]]
    _stage: str = ""
    _key: str = ""
    _kinds: Mapping[str, tuple[str, ...]] = field(default_factory=dict)

    def workdir(self) -> Path:
        """A folder of this unit's own that survives a crash or kill (checkpoints of a long computation, so a rerun
        resumes); the engine removes it once the unit's store is published."""
        path = Cache(self._cache_root).workdir(self._stage, self._key)
        path.mkdir(parents=True, exist_ok=True)
        return path

    def load(self, alias: str, member: str | None = None) -> StoreReader:
        """The upstream store known as ``alias``; ``member`` picks one when the dependency spans several members."""
        by_member = self._dep(alias)
        if member is None:
            if len(by_member) != 1:
                raise KeyError(f"dependency {alias!r} spans {len(by_member)} members; name one")
            (unit, key), = by_member.values()
        else:
            if member not in by_member:
                raise KeyError(f"dependency {alias!r} has no member {member!r}")
            unit, key = by_member[member]
        return StoreReader(Cache(self._cache_root).store_path(unit.stage, key), key)

    def load_all(self, alias: str) -> dict[str, StoreReader]:
        """member -> store of every member the dependency ``alias`` spans."""
        cache = Cache(self._cache_root)
        return {member if member != GLOBAL_MEMBER else None: StoreReader(cache.store_path(unit.stage, key), key)
                for member, (unit, key) in self._dep(alias).items()}

    def load_kind(self, kind: str) -> list[StoreReader]:
        """The stores of every stage providing ``kind`` (``Stage.reads``) that this unit reads: providers in pipeline
        order, each provider's members in plan order; a provider without a unit for this member adds none, nor one
        this unit does not read (``Stage.reads_from``)."""
        if kind not in self._kinds:
            raise KeyError(f"stage {self._stage!r} does not read kind {kind!r}; it reads: {sorted(self._kinds)}")
        return [store for alias in self._kinds[kind] if alias in self._deps
                for store in self.load_all(alias).values()]

    def logdir(self) -> Path:
        """A folder for this unit's by-products that are not results and need not be reproducible (logs with
        timings); unlike the store it is not checksummed, and it stays after publishing until gc drops the unit."""
        path = Cache(self._cache_root).logdir(self._stage, self._key)
        path.mkdir(parents=True, exist_ok=True)
        return path

    def dep_members(self, alias: str) -> list[str]:
        """The members the dependency ``alias`` spans, in plan order."""
        return list(self._dep(alias))

    def _dep(self, alias: str) -> dict[str, tuple[Any, str]]:
        if alias not in self._deps:
            raise KeyError(f"no dependency {alias!r}; declared: {sorted(self._deps)}")
        return self._deps[alias]
