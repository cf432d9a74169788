"""The notebook API: the same plan, run, status, verify, gc and store access as the CLI.

>>> from stages.app import workspace
>>> ws = workspace(cache=".normals-cache")
>>> ws.units("source", "synth-mini")          # [Unit(...), ...]
>>> store = ws.open("source", "synth-mini", "sphere100k")
>>> store["points"].shape, store.attrs["diag"]
"""
from __future__ import annotations

import dataclasses
import json
import os
import shutil
from collections import Counter
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

from filelock import Timeout

from pipeline.cache import Cache
from pipeline.datasets import DatasetView
from pipeline.errors import ENVIRONMENT_ERRNOS, EnvironmentFault, SetupError, StoreError
from pipeline.graph import PlanItem, Selection, Unit, build_plan, build_plans, stage_units
from pipeline.keys import canonical_json
from pipeline.manifest import Manifest, load_manifest
from pipeline.needs import lazy_plan, recovery_plan, store_reason
from pipeline.remote import REMOTE_ENV, Remote, configured_remote
from pipeline.runner import RunReport, UnitResult, run_plan
from pipeline.stage import Pipeline
from pipeline.store import StoreReader, read_record, seal_of, verify_arrays

DEFAULT_CACHE = ".normals-cache"


def default_cache_dir() -> Path:
    return Path(os.environ.get("NORMALS_CACHE") or DEFAULT_CACHE)


@dataclass
class CorruptStore:
    """A store verify found damaged; ``path`` is where it now is (its ``.corrupt-`` name once ``set_aside``)."""

    stage: str
    path: Path
    error: str
    set_aside: bool = True


@dataclass
class VerifyReport:
    """What verify found: stores checked, corrupt ones, and ``busy`` ones skipped because a writer held their unit's
    lock (verify them again once it is done)."""

    checked: int
    corrupt: list[CorruptStore]
    busy: list[Path]


@dataclass
class Transfer:
    """One unit's push or pull: outcome pushed / pulled / present (already at the destination) / absent (not at
    the source) / refused (a store that failed its checks; ``error`` says why in one line)."""

    item: PlanItem
    outcome: str
    error: str | None = None


class _OncePerUnit:
    """A stage's ``key_extra`` remembered by (dataset name, member, canonical params)."""

    def __init__(self, key_extra: Callable[[DatasetView, str | None, Any], Any]):
        self.key_extra = key_extra
        self.seen: dict[tuple[str, str | None, str], Any] = {}

    def __call__(self, view: DatasetView, member: str | None, params: Any) -> Any:
        memo = (view.name, member, canonical_json(params))
        if memo not in self.seen:
            self.seen[memo] = self.key_extra(view, member, params)
        return self.seen[memo]


class Workspace:
    """A pipeline, its manifests, one cache folder and the remote its plans consult.

    remote: a Remote (or its URL) that plans consult for missing stores; None (the default) for the configured one
    (``$NORMALS_REMOTE``, else a datasets file's ``remote``); False for none (``--no-remote``)."""

    # (pipeline, its planning copy): see _planning_pipeline
    _planning: tuple[Pipeline, Pipeline] | None = None

    def __init__(self, pipeline: Pipeline, manifests: Sequence[Path], cache: Path | str | None = None,
                 remote: Remote | str | Literal[False] | None = None):
        self.pipeline = pipeline
        self.manifest_paths = [Path(p) for p in manifests]
        self.cache = Cache(cache if cache is not None else default_cache_dir())
        self._manifest: Manifest | None = None
        self._views: dict[str, DatasetView] = {}
        self._remote = Remote(remote) if isinstance(remote, (str, os.PathLike)) else remote

    @property
    def remote(self) -> Remote | None:
        """The remote plans consult, or None."""
        if self._remote is None:
            self._remote = configured_remote(os.environ.get(REMOTE_ENV), self.manifest.remote) or False
        return self._remote or None

    def use_remote(self, remote: Remote | str | Literal[False] | None) -> None:
        """Consult ``remote`` from now on (False: none; None: the configured one)."""
        self._remote = Remote(remote) if isinstance(remote, (str, os.PathLike)) else remote

    def _lazy(self, plan: list[PlanItem], only: frozenset[str]) -> list[PlanItem]:
        remote = self.remote

        def on_remote(item: PlanItem) -> str | None:
            return remote.url if remote.has(item.unit.stage, item.key) else None

        return lazy_plan(plan, only, on_remote if remote is not None else None)

    @property
    def manifest(self) -> Manifest:
        if self._manifest is None:
            self._manifest = load_manifest(self.manifest_paths, self.pipeline.dataset_kinds)
        return self._manifest

    def view(self, name: str) -> DatasetView:
        """The resolved dataset ``name``."""
        if name not in self._views:
            self._views[name] = self.pipeline.resolve_dataset(self.manifest.entry(name), name)
        return self._views[name]

    def dataset_names(self, names: Iterable[str] | None = None) -> list[str]:
        """``names`` as given, every dataset for ``all``, or the manifest default when empty."""
        names = list(names or [])
        if "all" in names:
            return sorted(self.manifest.datasets)
        if names:
            return names
        if self.manifest.default is None:
            raise SetupError("no --dataset given and the manifest names no default")
        return [self.manifest.default]

    def plan(self, datasets: Iterable[str] | None = None, only: Iterable[str] = (), force: Iterable[str] = (),
             params: Mapping[str, Mapping[str, Any]] | None = None, lazy: bool = True) -> list[PlanItem]:
        """Every unit of the selection with its action: ``run``, ``reuse``, and with ``lazy`` (the default) ``skip``
        for a missing store no result needs and ``pull`` for a needed one the remote holds (pipeline.needs)."""
        views = [self.view(n) for n in self.dataset_names(datasets)]
        selection = Selection(frozenset(only), frozenset(force), params or {})
        plan = build_plan(self._planning_pipeline(), views, self.cache, selection, self.view)
        return self._lazy(plan, selection.only) if lazy else plan

    def plan_many(self, datasets: Iterable[str] | None,
                  settings: Sequence[tuple[Iterable[str], Mapping[str, Mapping[str, Any]] | None]],
                  force: Iterable[str] = ()) -> list[list[PlanItem]]:
        """``[self.plan(datasets, only, force, params) for only, params in settings]``, made together: the cache is
        looked at once, and the units that two settings resolve alike (a stage whose parameters and upstream
        stages' parameters agree) are planned once. The plans describe the cache as it was when this was called."""
        views = [self.view(n) for n in self.dataset_names(datasets)]
        selections = [Selection(frozenset(only), frozenset(force), params or {}) for only, params in settings]
        plans = build_plans(self._planning_pipeline(), views, self.cache, selections, self.view)
        return [self._lazy(plan, selection.only) for plan, selection in zip(plans, selections)]

    def _planning_pipeline(self) -> Pipeline:
        """The pipeline whose stages' ``key_extra`` are computed once per (dataset, member, params) in this
        workspace: a key_extra is a function of those alone, some are slow (installed package versions, torch's
        build), and a report plans once per parameter setting over mostly the same units."""
        if self._planning is None or self._planning[0] is not self.pipeline:
            stages = tuple(dataclasses.replace(s, key_extra=_OncePerUnit(s.key_extra)) if s.key_extra else s
                           for s in self.pipeline.stages)
            self._planning = (self.pipeline, dataclasses.replace(self.pipeline, stages=stages))
        return self._planning[1]

    def run(self, datasets: Iterable[str] | None = None, only: Iterable[str] = (), force: Iterable[str] = (),
            params: Mapping[str, Mapping[str, Any]] | None = None, scheduler: str = "threads",
            workers: int | None = None, keep_going: bool = False, on_done=None,
            plan: list[PlanItem] | None = None) -> RunReport:
        plan = plan if plan is not None else self.plan(datasets, only, force, params)
        views = {item.unit.dataset: self.view(item.unit.dataset) for item in plan}
        self.cache.clean_stale()
        first = next((item for item in plan if item.action in ("run", "pull")), None)
        if first is not None:
            # one clear line up front on a read-only cache, instead of the same refusal once per unit
            lock = self.cache.lock(first.key)
            try:
                lock.acquire(timeout=0)
                lock.release()
            except Timeout:  # another run is computing it: the runner waits for that one
                pass
        remote = self.remote if any(item.action == "pull" for item in plan) else None
        location = remote.location if remote is not None else None
        report = run_plan(plan, views, self.pipeline, self.cache, scheduler, workers, keep_going, on_done, location)
        recovered: list[UnitResult] = []
        # a pass can find one more damaged store upstream of the last: at most one pass per stage of a chain
        for _ in self.pipeline.stages:
            damaged = [r for r in report.results if r.set_aside]
            if not damaged:
                break
            recovered += damaged
            before = {r.unit: r for r in report.results}
            done = {u for u, r in before.items() if r.status in ("computed", "pulled")}
            broken = {u for u, r in before.items() if r.status == "failed" and not r.set_aside}
            plan = recovery_plan(plan, done, broken, lambda i: self.cache.is_complete(i.unit.stage, i.key))
            again = {r.unit: r for r in run_plan(plan, views, self.pipeline, self.cache, scheduler, workers,
                                                  keep_going, on_done, location).results}
            report = RunReport([before[item.unit] if item.unit in done or (
                item.action == "skip" and before[item.unit].status in ("failed", "skipped", "not run"))
                else again[item.unit] for item in plan])
        report.recovered = recovered
        return report

    def _stage_set(self, names: Iterable[str] | None, option: str) -> set[str] | None:
        """``names`` as a set (None stays None), or SetupError ``OPTION NAME: unknown stage`` for one that is none."""
        if names is None:
            return None
        chosen = set(names)
        for name in sorted(chosen):
            if name not in self.pipeline.stage_names:
                raise SetupError(f"{option} {name}: unknown stage (stages: {', '.join(self.pipeline.stage_names)})")
        return chosen

    def transfer(self, direction: Literal["push", "pull"], remote: Remote, datasets: Iterable[str] | None = None,
                 only: Iterable[str] = (), params: Mapping[str, Mapping[str, Any]] | None = None,
                 stages: Iterable[str] | None = None, on_done=None) -> list[Transfer]:
        """Push the selection's complete stores to ``remote``, or pull the ones missing here that it holds, each
        under its unit's lock; a Transfer per unit of the selection (``stages``: of those stages only).
        ``on_done(transfer)`` is called after each. A pulled store is checked before it is published: one that fails
        is refused (its error kept) and the others go on. A remote that cannot be reached stops it
        (RemoteUnavailable)."""
        wanted = self._stage_set(stages, "--stage")
        out = []
        plan = self.plan(datasets, only, params=params, lazy=False)
        if direction == "pull":
            self.cache.clean_stale()  # what killed pulls left
        for item in plan:
            stage, key = item.unit.stage, item.key
            if wanted is not None and stage not in wanted:
                continue
            path, error = self.cache.store_path(stage, key), None
            try:
                if direction == "push":
                    if not self.cache.is_complete(stage, key):
                        outcome = "absent"
                    else:
                        with self.cache.lock(key):
                            outcome = "pushed" if remote.push(stage, path, key) else "present"
                elif self.cache.is_complete(stage, key):
                    outcome = "present"
                elif not remote.has(stage, key):
                    outcome = "absent"
                else:
                    with self.cache.lock(key):
                        outcome = "pulled" if remote.pull(stage, path, key) else "present"
            except StoreError as exc:
                outcome, error = "refused", str(exc)
            out.append(Transfer(item, outcome, error))
            if on_done is not None:
                on_done(out[-1])
        return out

    def units(self, stage: str, dataset: str | None = None) -> list[Unit]:
        """Every unit of ``stage`` in ``dataset`` (default dataset when None)."""
        view = self.view(self.dataset_names([dataset] if dataset else None)[0])
        return [Unit(stage, view.name, s) for s in stage_units(self.pipeline.stage(stage), view)]

    def open(self, stage: str, dataset: str | None = None, member: str | None = None,
             params: Mapping[str, Mapping[str, Any]] | None = None) -> StoreReader:
        """The complete store of a unit for the current parameters; StoreError if it is not computed."""
        return self.open_many(stage, dataset, [member], params)[member]

    def open_many(self, stage: str, dataset: str | None = None, members: Iterable[str | None] | None = None,
                  params: Mapping[str, Mapping[str, Any]] | None = None,
                  plan: list[PlanItem] | None = None) -> dict[str | None, StoreReader]:
        """member -> the complete store of each unit of ``stage`` in ``members`` (default: every unit), all from one
        plan: ``plan`` when given (one made for ``params``, e.g. the one a run just executed: its units are complete
        now), else a new one. StoreError names the first unit that is not computed."""
        dataset = self.dataset_names([dataset] if dataset else None)[0]
        plan = plan if plan is not None else self.plan([dataset], only=[stage], params=params)
        items = {i.unit.member: i for i in plan if i.unit.stage == stage and i.unit.dataset == dataset}
        stores = {}
        for member in items if members is None else members:
            item = items.get(member)
            if item is None:
                known = list(items)
                raise SetupError(f"stage {stage!r} has no unit for member {member!r} in {dataset!r}"
                                 f" (members: {', '.join(map(str, known[:8]))}{'…' if len(known) > 8 else ''})")
            if not self.cache.is_complete(stage, item.key):
                why = store_reason(item).detail if item.action != "reuse" else "its store is gone"
                raise StoreError(f"{item.unit} is not computed for the current parameters ({why}); "
                                 f"run `normals run --dataset {dataset} --only {stage}`")
            stores[member] = StoreReader(self.cache.store_path(stage, item.key), item.key)
        return stores

    def status(self, datasets: Iterable[str] | None = None,
               params: Mapping[str, Mapping[str, Any]] | None = None) -> dict[str, Counter]:
        """Per stage: counts of complete / missing / stale units."""
        out: dict[str, Counter] = {s.name: Counter() for s in self.pipeline.stages}
        for item in self.plan(datasets, params=params, lazy=False):
            reason = item.reasons[0]
            state = ("complete" if item.action == "reuse"
                     else "missing" if reason.kind == "missing" else "stale")
            out[item.unit.stage][state] += 1
        return out

    def verify(self) -> VerifyReport:
        """Re-read every complete store against its checksums; damaged ones (an incomplete store too) are set aside
        and the next run recomputes them. Each store is checked under its unit's lock, taken without waiting: a
        store a writer holds is skipped as busy, and one that vanishes meanwhile is not counted. On a read-only
        cache it checks without locks (nothing can write there) and reports what it cannot set aside."""
        checked, corrupt, busy = 0, [], []
        for stage, path in list(self.cache.iter_store_dirs()):
            if not path.name.endswith(".zarr"):
                continue
            key = path.name[: -len(".zarr")]
            lock, held = self.cache.lock(key), False
            try:
                lock.acquire(timeout=0)
                held = True
            except Timeout:
                busy.append(path)
                continue
            except EnvironmentFault:
                pass
            try:
                outcome = self._verify_one(stage, key, path)
            finally:
                if held:
                    lock.release()
            if outcome is not None:
                checked += 1
                if isinstance(outcome, CorruptStore):
                    corrupt.append(outcome)
        return VerifyReport(checked, corrupt, busy)

    def _verify_one(self, stage: str, key: str, path: Path) -> CorruptStore | bool | None:
        """True if the store at ``path`` is sound, a CorruptStore if not, None if it is gone."""
        seal = seal_of(path, key)
        if seal is None:
            return None
        try:
            if seal[0] is None:
                raise StoreError(f"{path}: incomplete store (no completion record)")
            verify_arrays(path, seal[0])
            return True
        except StoreError as exc:
            error = str(exc)
        try:
            target = self.cache.quarantine(stage, key, seal)
        except OSError as exc:
            if exc.errno not in ENVIRONMENT_ERRNOS:
                raise
            return CorruptStore(stage, path, f"{error}; not set aside: read-only cache ({exc.strerror})", False)
        if target is None:  # replaced since it was read (only possible unlocked): the new one is not this one
            return None
        return CorruptStore(stage, target, error)

    def gc(self, params: Mapping[str, Mapping[str, Any]] | None = None, dry_run: bool = False,
           keep_stages: Iterable[str] | None = None) -> list[Path]:
        """Remove stores that no current plan of any manifest dataset references, damaged stores set aside,
        temporaries of writers that are gone (``Cache.clean_stale``), and working and log folders of units no plan
        references. Datasets that cannot be resolved keep what their unit records reference. ``keep_stages``: keep
        referenced stores of these stages only (e.g. the pipeline's ``results``), dropping intermediate ones, which
        the lazy plan recomputes only where a unit that runs needs them."""
        kept_stages = self._stage_set(keep_stages, "gc --keep")
        keep: set[str] = set()
        for name in sorted(self.manifest.datasets):
            try:
                keep.update(item.key for item in self.plan([name], params=params, lazy=False)
                            if kept_stages is None or item.unit.stage in kept_stages)
            except SetupError:
                base = self.cache.root / "units" / name
                for record in base.rglob("*.json") if base.is_dir() else []:
                    if kept_stages is None or record.parent.name in kept_stages:
                        keep.add(json.loads(record.read_text()).get("key", ""))
        removed = self.cache.clean_stale(dry_run=dry_run)
        for stage, path in list(self.cache.iter_store_dirs()):
            key, _, suffix = path.name.partition(".zarr")
            if suffix.startswith((".tmp-", ".old-")):  # clean_stale's: what it kept, a live writer holds
                continue
            if suffix == "" and key in keep and read_record(path, key) is not None:
                continue
            removed.append(path)
            if not dry_run:
                shutil.rmtree(path, ignore_errors=True)
        for path in sorted(p for folder in ("work", "logs") for p in (self.cache.root / folder).glob("*/*")):
            if path.name not in keep:
                removed.append(path)
                if not dry_run:
                    shutil.rmtree(path, ignore_errors=True)
        return removed
