"""Units (stage x member, or one global unit per dataset), their dependencies, selection and the plan.

A unit's key is computed from its inputs (params, code version, upstream keys, input-file checksums), never from
its outputs, so the whole plan is known before anything runs. Each plan item says run or reuse and why (the lazy
pass of pipeline.needs then skips what no result needs); reasons are
data (``Reason``), root causes rather than the cascade: a unit that reruns because its upstream reruns names the
upstream and that upstream's own cause.

Two declarations on a ``Dep`` shape a dataset's plan before any key is made (``pipeline.stage.Dep``):
- ``derive``: upstream parameters that follow from the consumer's. Consumers are settled first, so a derived value
  can decide a further upstream's; the value then holds for every unit of the upstream stage, and a given value that
  differs is a SetupError naming both sides. A derivation binds only where the consumer reads some unit of that
  upstream in the dataset (a dataset without training shapes asks nothing of a trainer's inputs); pipeline.params
  settles them.
- ``keyed_by``: the upstream parameters that decide what the consumer reads. The consumer's provenance records, for
  that upstream, the key of the upstream's provenance with every other parameter at its default, so a parameter it
  does not read cannot change its key; the store it loads is still the upstream unit's own.
- ``when``: whether the consumer reads the upstream at all, from the consumer's (settled) params; a Dep whose
  ``when`` is false is left out everywhere: members, key, derivation, closure.

A stage declared ``on_demand`` has only the units its consumers read (of those ``applies`` admits). Consumers are
settled before their upstreams, so its units are known once its consumers' params are final: ``_Units`` works them
out then, consumer first.
"""
from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

from pipeline.cache import GLOBAL_MEMBER, Cache, FileDigests, StoreListing
from pipeline.datasets import DatasetView
from pipeline.errors import SetupError
from pipeline.keys import key_of, normalise
from pipeline.params import build_params, derive_params, did_you_mean, merge_params
from pipeline.stage import Dep, Pipeline, ProvidedMembers, Stage

REASON_KINDS = ("missing", "params", "version", "upstream", "input", "forced", "corrupt", "cached")


@dataclass(frozen=True, order=True)
class Unit:
    """One unit of work: a stage on one member of a dataset, or a global stage on a whole dataset (member None)."""

    stage: str
    dataset: str
    member: str | None = None

    def __str__(self) -> str:
        return f"{self.stage}:{self.dataset}" + (f"/{self.member}" if self.member is not None else "")


@dataclass(frozen=True)
class Reason:
    """Why a unit runs or is reused: a kind from REASON_KINDS and a short predicate."""

    kind: str
    detail: str


@dataclass
class PlanItem:
    """A unit with its key, action and reasons. ``deps``: alias -> {member or '_global': (unit, key of the store it
    loads)}; ``provenance["deps"]`` holds the keys its own key is made of (they differ where a Dep is ``keyed_by``).
    ``derived``: param -> the consumer settings a derived value of this unit's params follows from."""

    unit: Unit
    key: str
    action: str
    reasons: tuple[Reason, ...]
    params: Any
    deps: dict[str, dict[str, tuple[Unit, str]]]
    provenance: dict[str, Any]
    derived: dict[str, str] = field(default_factory=dict)

    @property
    def forced(self) -> bool:
        return any(r.kind == "forced" for r in self.reasons)

    def to_json(self) -> dict[str, Any]:
        return {"stage": self.unit.stage, "dataset": self.unit.dataset, "member": self.unit.member,
                "unit": str(self.unit), "key": self.key, "action": self.action, "reason": self.reasons[0].kind,
                "reasons": [{"kind": r.kind, "detail": r.detail} for r in self.reasons],
                "params": self.provenance["params"], "derived": self.derived}


@dataclass
class Selection:
    """Which units a command touches. only: target stages (plus what they need); force: stages to recompute."""

    only: frozenset[str] = frozenset()
    force: frozenset[str] = frozenset()
    overrides: Mapping[str, Mapping[str, Any]] = field(default_factory=dict)


def topological_stages(pipeline: Pipeline) -> list[Stage]:
    """Stages ordered so every stage comes after its upstreams; a cycle or unknown upstream is a SetupError."""
    by_name = {s.name: s for s in pipeline.stages}
    if len(by_name) != len(pipeline.stages):
        raise SetupError("two stages share a name")
    order: list[Stage] = []
    state: dict[str, str] = {}

    def visit(name: str, path: list[str]) -> None:
        if state.get(name) == "done":
            return
        if state.get(name) == "active":
            cycle = path[path.index(name):] + [name]
            raise SetupError(f"stage cycle: {' -> '.join(cycle)}")
        state[name] = "active"
        for dep in by_name[name].deps:
            if dep.stage not in by_name:
                raise SetupError(f"stage {name!r} depends on unknown stage {dep.stage!r}"
                                 f"{did_you_mean(dep.stage, by_name)}")
            visit(dep.stage, path + [name])
        state[name] = "done"
        order.append(by_name[name])

    for stage in pipeline.stages:
        visit(stage.name, [])
    return order


def stage_units(stage: Stage, view: DatasetView, params: Any = None) -> list[str | None]:
    """The members of ``view`` that ``stage`` makes a unit for ([None] for a global stage) under its ``params``
    (None: the stage's defaults)."""
    if stage.enabled is not None and not stage.enabled(view, stage.params() if params is None else params):
        return []
    if stage.scope == "global":
        return [None] if stage.applies is None or stage.applies(view, None) else []
    return [s for s in view.members if stage.applies is None or stage.applies(view, s)]


def _param_changes(stage: str, old: Mapping, new: Mapping, derived: Mapping[str, str]) -> list[str]:
    changes = []
    for name in sorted(set(old) | set(new)):
        if old.get(name, "∅") != new.get(name, "∅"):
            cause = f" (from {derived[name]})" if name in derived else ""
            changes.append(f"{stage}.{name} {old.get(name, '∅')}→{new.get(name, '∅')}{cause}")
    return changes


def _reasons_for_run(item_prov: dict, record: dict | None, unit: Unit, upstream_items: dict[Unit, "PlanItem"],
                     deps: dict[str, dict[str, tuple[Unit, str]]], derived: Mapping[str, str]) -> list[Reason]:
    if record is None:
        return [Reason("missing", "never computed")]
    old = record.get("provenance", {})
    reasons = []
    if old.get("version") != item_prov["version"]:
        reasons.append(Reason("version", f"code version {old.get('version')}→{item_prov['version']}"))
    if old.get("params") != item_prov["params"]:
        changes = _param_changes(unit.stage, old.get("params") or {}, item_prov["params"], derived)
        reasons.append(Reason("params", "params changed: " + ", ".join(changes)))
    if old.get("inputs") != item_prov["inputs"] or old.get("extra") != item_prov["extra"]:
        changed = sorted(n for n in set(old.get("inputs", {})) | set(item_prov["inputs"])
                         if old.get("inputs", {}).get(n) != item_prov["inputs"].get(n))
        reasons.append(Reason("input", "input changed: " + (", ".join(changed) if changed else "dataset entry")))
    if old.get("deps") != item_prov["deps"]:
        details = []
        for alias, by_member in deps.items():
            for member, (dep_unit, _) in by_member.items():
                if (old.get("deps", {}).get(alias) or {}).get(member) == item_prov["deps"][alias][member]:
                    continue
                dep_item = upstream_items.get(dep_unit)
                root = ("; ".join(r.detail for r in dep_item.reasons) if dep_item and dep_item.action == "run"
                        else "key changed")
                details.append(f"{dep_unit} ({root})")
        reasons.append(Reason("upstream", "upstream changed: " + ", ".join(details[:3])
                              + (f" and {len(details) - 3} more" if len(details) > 3 else "")))
    return reasons or [Reason("missing", "store absent")]


def _dep_members(pipeline: Pipeline, stage: Stage, dep: Dep, view: DatasetView, member: str | None,
                 units_of: Mapping[str, list[str | None]], params: Any) -> list[str | None]:
    """The members of ``dep.stage`` that ``stage``'s unit for ``member`` reads (``dep`` taken: its ``when`` holds)
    under ``stage``'s ``params``. ``units_of``: the members each stage may have a unit for (an on-demand stage's
    candidates)."""
    if dep.members is not None:
        return list(dep.members(view, member))
    if dep.select is not None:
        return list(dep.select(view, member, params))
    if pipeline.stage(dep.stage).scope == "global":
        return [None]
    if stage.scope == "member":
        return [member]
    return sorted(units_of[dep.stage])


def active_deps(stage: Stage, params: Mapping[str, Any]) -> tuple[Dep, ...]:
    """The Deps ``stage`` takes under ``params`` (stage -> Params): those without ``when`` or whose ``when`` holds."""
    return tuple(d for d in stage.deps if d.when is None or d.when(params[stage.name]))


class _Units:
    """stage name -> the members of ``view`` it has units for: ``stage_units``, or for an on-demand stage those its
    consumers' units read through the Deps they take. An on-demand stage's units are worked out (and kept) the first
    time they are asked for, which must be once its consumers' params are final (``derive_params`` asks for a
    stage's units only after settling it and every consumer)."""

    def __init__(self, pipeline: Pipeline, stages: Sequence[Stage], view: DatasetView, params: Mapping[str, Any],
                 others: Mapping[str, "_Units"] | None = None):
        self.pipeline, self.view, self.params = pipeline, view, params
        self.others = others if others is not None else {}
        self.by_name = {s.name: s for s in stages}
        self.candidates = {s.name: stage_units(s, view, params[s.name]) for s in stages}
        self.consumers: dict[str, list[tuple[Stage, Dep]]] = {}
        for stage in stages:
            for dep in stage.deps:
                self.consumers.setdefault(dep.stage, []).append((stage, dep))
        self.demanded: dict[str, list[str | None]] = {}

    def dataset_of(self, stage: Stage, dep: Dep) -> str:
        """The dataset whose units of ``dep.stage`` the Dep reads under ``stage``'s params."""
        other = dep.dataset(self.params[stage.name]) if dep.dataset is not None else None
        return other or self.view.name

    def reads(self, stage: Stage, dep: Dep, member: str | None) -> list[str | None]:
        """The members of ``dep.stage`` in this dataset that ``stage``'s unit for ``member`` reads; none where
        ``dep`` is not taken or reads another dataset's units."""
        if dep.when is not None and not dep.when(self.params[stage.name]):
            return []
        if self.dataset_of(stage, dep) != self.view.name:
            return []
        members = _dep_members(self.pipeline, stage, dep, self.view, member, self.candidates,
                               self.params[stage.name])
        if isinstance(dep.members, ProvidedMembers):  # a provider disabled in this dataset provides nothing
            return [m for m in members if m in self.candidates[dep.stage]]
        return members

    def target(self, stage: Stage, dep: Dep, member: str | None) -> tuple["_Units", list[str | None]]:
        """(the units of the dataset ``dep`` reads, the members of ``dep.stage`` there that ``stage``'s unit for
        ``member`` reads); another dataset must have been planned (in ``others``)."""
        name = self.dataset_of(stage, dep)
        if name == self.view.name:
            return self, self.reads(stage, dep, member)
        other = self.others[name]
        return other, _dep_members(self.pipeline, stage, dep, other.view, member, other.candidates,
                                   self.params[stage.name])

    def __getitem__(self, name: str) -> list[str | None]:
        if not self.by_name[name].on_demand:
            return self.candidates[name]
        if name not in self.demanded:
            wanted = {m for consumer, dep in self.consumers.get(name, ())
                      for unit in self[consumer.name] for m in self.reads(consumer, dep, unit)}
            self.demanded[name] = [m for m in self.candidates[name] if m in wanted]
        return self.demanded[name]


def _keyed_params(pipeline: Pipeline, stage: Stage, dep: Dep, params: Mapping[str, Any]) -> Any:
    """The upstream params ``stage``'s key carries for ``dep`` (which has ``keyed_by``): those it names, the others
    at their defaults, as key JSON."""
    upstream = params[dep.stage]
    names = list(dep.keyed_by(params[stage.name]))
    upstream_stage = pipeline.stage(dep.stage)
    fields = upstream_stage.params.model_fields
    unknown = [n for n in names if n not in fields]
    if unknown:
        raise SetupError(f"stage {stage.name!r} keys {dep.stage!r} by {unknown[0]!r}, which is no parameter of it")
    return {**normalise(upstream_stage.retired_values),
            **normalise(type(upstream)(**{n: getattr(upstream, n) for n in names}).key_json())}


def _closure(stages: Sequence[Stage], units_of: _Units, only: frozenset[str]) -> set[tuple[str, str | None]]:
    """(stage, member) of the units of ``only`` in the view and, transitively, of the units they read. A member an
    upstream stage has no unit for is kept too, so that building its reader names it (a SetupError)."""
    by_name = {s.name: s for s in stages}
    keep: set[tuple[str, str | None]] = set()
    stack = [(name, member) for name in only for member in units_of[name]]
    while stack:
        unit = stack.pop()
        if unit in keep:
            continue
        keep.add(unit)
        stage = by_name[unit[0]]
        if unit[1] not in units_of[stage.name]:
            continue
        for dep in stage.deps:
            stack.extend((dep.stage, m) for m in units_of.reads(stage, dep, unit[1]))
    return keep


def build_plan(pipeline: Pipeline, views: Sequence[DatasetView], cache: Cache, selection: Selection,
               resolve: Callable[[str], DatasetView] | None = None) -> list[PlanItem]:
    """Every selected unit, in dependency order, with its key, action and reasons.

    With ``selection.only`` only the targets' units and their upstream units are built (their closure); parameter
    derivation still sees every stage of the pipeline, so each unit's key, action and reasons are those it has in
    the plan of every stage, restricted to that closure.
    """
    return build_plans(pipeline, views, cache, [selection], resolve)[0]


def build_plans(pipeline: Pipeline, views: Sequence[DatasetView], cache: Cache,
                selections: Sequence[Selection],
                resolve: Callable[[str], DatasetView] | None = None) -> list[list[PlanItem]]:
    """One plan per selection (``build_plan``'s), made together: the cache's store folders are listed once, and a
    unit whose stage and upstream stages resolve to the same parameters (and derivations, and forcing) in two
    selections is built once, its item shared by both plans.

    A Dep that reads another dataset (``Dep.dataset``) adds the closure of that dataset's upstream stage to the plan,
    resolved by ``resolve(name)`` (the views given are used first) and planned under the same selection's
    parameters, before the unit that reads it."""
    stages = topological_stages(pipeline)
    for selection in selections:
        for name in selection.only | selection.force:
            if name not in pipeline.stage_names:
                raise SetupError(f"unknown stage {name!r}{did_you_mean(name, pipeline.stage_names)}")
    digests = FileDigests(cache)
    listing = StoreListing(cache)
    shared: dict[tuple[str, str, str], dict[str | None, PlanItem]] = {}
    known = {view.name: view for view in views}

    def view_of(name: str) -> DatasetView:
        if name not in known:
            if resolve is None:
                raise SetupError(f"a dependency reads dataset {name!r}, which this plan cannot resolve")
            known[name] = resolve(name)
        return known[name]

    plans = []
    for selection in selections:
        state = _PlanState(selection, digests, listing, {}, shared, view_of)
        for view in views:
            _plan_view(pipeline, stages, view, selection, state)
        plans.append(list(state.items.values()))
    digests.save()
    return plans


@dataclass
class _PlanState:
    """One selection's planning: its items so far, each planned dataset's units, the (dataset, stage) closures planned
    for other datasets' readers, the params given in other datasets whose fields a derivation read (dataset ->
    stage -> Params, before derivation), and what all selections share. shared: (dataset, stage, the setting of it
    and its upstream stages) -> member -> the item already built for it under that setting (in another selection)."""

    selection: Selection
    digests: FileDigests
    listing: StoreListing
    items: dict[Unit, PlanItem]
    shared: dict[tuple[str, str, str], dict[str | None, PlanItem]]
    view_of: Callable[[str], DatasetView]
    units: dict[str, "_Units"] = field(default_factory=dict)
    planned: set[tuple[str, str]] = field(default_factory=set)
    given: dict[str, dict[str, Any]] = field(default_factory=dict)


def _plan_other(pipeline: Pipeline, stages: Sequence[Stage], name: str, stage: str, state: _PlanState) -> None:
    """Plan the closure of ``stage`` in dataset ``name`` (once per selection), for a Dep that reads it from another
    dataset. This ends: a Dep reads an earlier stage of the stage graph, whichever dataset it reads it from, so the
    datasets' reads cannot go round in a cycle (a dataset partly planned has its earlier stages' items already)."""
    if (name, stage) in state.planned:
        return
    selection = state.selection
    _plan_view(pipeline, stages, state.view_of(name), Selection(frozenset({stage}), selection.force,
                                                                selection.overrides), state)
    state.planned.add((name, stage))


def _given_params(pipeline: Pipeline, stages: Sequence[Stage], view: DatasetView,
                  selection: Selection) -> tuple[dict[str, dict[str, Any]], dict[str, Any]]:
    """(the values given for ``view``: its manifest entry's params under the selection's overrides, stage -> the
    Params they make there, before derivation)."""
    given = merge_params(getattr(view.entry, "params", None) or {}, selection.overrides)
    params = build_params(pipeline, given)
    for stage in stages:
        if stage.in_dataset is not None:
            params[stage.name] = stage.in_dataset(view, params[stage.name])
    return given, params


def _plan_view(pipeline: Pipeline, stages: Sequence[Stage], view: DatasetView, selection: Selection,
               state: _PlanState) -> None:
    """Add the items of ``view``'s selected units to ``state.items``, after those of the other datasets' units they
    read."""
    digests, listing, items, shared = state.digests, state.listing, state.items, state.shared
    given, params = _given_params(pipeline, stages, view, selection)
    units_of = _Units(pipeline, stages, view, params, state.units)  # reads params as derivation settles them
    state.units.setdefault(view.name, units_of)

    def given_as(stage_name: str, param: str) -> str:
        value = getattr(params[stage_name], param)
        if param in selection.overrides.get(stage_name, {}):
            return f"-p {stage_name}.{param}={value}"
        where = getattr(view.entry, "where", None)
        return f"{where + ': ' if where else ''}dataset {view.name!r} params {stage_name}.{param}={value}"

    def reads(stage: Stage, dep: Dep) -> bool:
        return any(units_of.reads(stage, dep, m) for m in units_of[stage.name])

    def read_from(stage: Stage, owner: str) -> tuple[str, Any] | None:
        dep = next((d for d in active_deps(stage, params) if d.stage == owner), None)
        other = units_of.dataset_of(stage, dep) if dep is not None else view.name
        if other == view.name:
            return None
        if other not in state.given:
            state.given[other] = _given_params(pipeline, stages, state.view_of(other), selection)[1]
        return other, state.given[other][owner]

    # every stage, in the closure or not: a derived value holds plan-wide
    derived = derive_params(stages, params, given, given_as, reads, read_from)
    wanted = _closure(stages, units_of, selection.only) if selection.only else None
    settings: dict[str, str] = {}
    for stage in stages:
        stage_params = params[stage.name]
        params_json = {**normalise(stage.retired_values), **normalise(stage_params.key_json())}
        stage_derived = derived.get(stage.name, {})
        taken = active_deps(stage, params)
        # what decides this stage's items besides the cache: its own setting and its upstream stages' (an
        # on-demand stage's members are decided by its consumers, whose settings name its own)
        settings[stage.name] = key_of([params_json, stage_derived, stage.name in selection.force,
                                       sorted({settings[d.stage] for d in taken})])
        members = (units_of[stage.name] if wanted is None
                   else [m for m in units_of[stage.name] if (stage.name, m) in wanted])
        if not members:
            continue
        for dep in taken:
            other = units_of.dataset_of(stage, dep)
            if other != view.name:
                _plan_other(pipeline, stages, other, dep.stage, state)
        built = shared.setdefault((view.name, stage.name, settings[stage.name]), {})
        keyed = None
        for member in members:
            unit = Unit(stage.name, view.name, member)
            if member in built:
                items[unit] = built[member]
                continue
            if keyed is None:
                keyed = {dep.name: _keyed_params(pipeline, stage, dep, params) for dep in taken
                         if dep.keyed_by is not None}
            items[unit] = built[member] = _plan_item(pipeline, stage, view, unit, stage_params, params_json,
                                                     stage_derived, keyed, taken, units_of, selection, digests,
                                                     listing, items)


def _plan_item(pipeline: Pipeline, stage: Stage, view: DatasetView, unit: Unit, stage_params: Any, params_json: Any,
               stage_derived: Mapping[str, str], keyed: Mapping[str, Any], taken: Sequence[Dep], units_of: _Units,
               selection: Selection, digests: FileDigests, listing: StoreListing,
               items: Mapping[Unit, PlanItem]) -> PlanItem:
    """The item of one unit, whose upstream units' items are in ``items``; ``taken``: the Deps it takes."""
    member = unit.member
    deps: dict[str, dict[str, tuple[Unit, str]]] = {}
    dep_keys: dict[str, dict[str, str]] = {}
    for dep in taken:
        entry, key_entry = {}, {}
        there, dep_members = units_of.target(stage, dep, member)
        for dep_member in dep_members:
            if dep_member not in there[dep.stage]:
                raise SetupError(f"{unit} needs {Unit(dep.stage, there.view.name, dep_member)}, which dataset "
                                 f"{there.view.name!r} does not have")
            dep_item = items[Unit(dep.stage, there.view.name, dep_member)]
            entry[dep_member or GLOBAL_MEMBER] = (dep_item.unit, dep_item.key)
            key_entry[dep_member or GLOBAL_MEMBER] = (
                key_of({**dep_item.provenance, "params": keyed[dep.name]}) if dep.name in keyed
                else dep_item.key)
        deps[dep.name], dep_keys[dep.name] = entry, key_entry
    inputs: dict[str, str] = {}
    if stage.input_files is not None:
        files = stage.input_files(view, member, stage_params)
        labelled = files.items() if isinstance(files, Mapping) else ((p.name, p) for p in files)
        for label, path in labelled:
            if label in inputs:
                raise SetupError(f"{unit}: two input files are named {label!r}")
            try:
                inputs[label] = digests.digest(path)
            except OSError as exc:
                raise SetupError(f"{path}: cannot read ({exc.strerror or exc})") from None
    provenance = {
        "stage": stage.name, "version": stage.version, "params": params_json,
        "shape": member,  # the field kept its first name: renaming it would change every key
        "deps": dep_keys,
        "inputs": inputs,
        "extra": normalise(stage.key_extra(view, member, stage_params)) if stage.key_extra else None,
    }
    key = key_of(provenance)
    if stage.name in selection.force:
        action, reasons = "run", [Reason("forced", "--force " + stage.name)]
    elif listing.is_complete(stage.name, key):
        action, reasons = "reuse", [Reason("cached", "complete store for this key")]
    elif listing.is_incomplete(stage.name, key):
        action, reasons = "run", [Reason("corrupt", "incomplete store (no completion record)")]
    elif (damage := listing.damage(stage.name, key)) is not None:
        action, reasons = "run", [Reason("corrupt", f"damaged store: {damage}")]
    elif listing.has_corrupt(stage.name, key):
        action, reasons = "run", [Reason("corrupt", "damaged store set aside (by verify or a reader)")]
    else:
        record = listing.cache.read_unit_record(view.name, stage.name, member)
        action, reasons = "run", _reasons_for_run(provenance, record, unit, items, deps, stage_derived)
    return PlanItem(unit, key, action, tuple(reasons), stage_params, deps, provenance, dict(stage_derived))
