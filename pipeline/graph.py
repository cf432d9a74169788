"""Units (stage x member, or one global unit per dataset), their dependencies, selection and the plan.

A unit's key is computed from its inputs (params, code version, upstream keys, input-file checksums), never from
its outputs, so the whole plan is known before anything runs. Each plan item says run or reuse and why; reasons are
data (``Reason``), root causes rather than the cascade: a unit that reruns because its upstream reruns names the
upstream and that upstream's own cause.
"""
from __future__ import annotations

import difflib
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

from pydantic import ValidationError

from pipeline.cache import GLOBAL_MEMBER, Cache, FileDigests
from pipeline.datasets import DatasetView
from pipeline.errors import SetupError
from pipeline.keys import key_of, normalise
from pipeline.stage import Pipeline, Stage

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
    """A unit with its key, action and reasons. ``deps``: alias -> {member or '_global': (unit, key)}."""

    unit: Unit
    key: str
    action: str
    reasons: tuple[Reason, ...]
    params: Any
    deps: dict[str, dict[str, tuple[Unit, str]]]
    provenance: dict[str, Any]

    @property
    def forced(self) -> bool:
        return any(r.kind == "forced" for r in self.reasons)

    def to_json(self) -> dict[str, Any]:
        return {"stage": self.unit.stage, "dataset": self.unit.dataset, "member": self.unit.member,
                "unit": str(self.unit), "key": self.key, "action": self.action, "reason": self.reasons[0].kind,
                "reasons": [{"kind": r.kind, "detail": r.detail} for r in self.reasons]}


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
                raise SetupError(f"stage {name!r} depends on unknown stage {dep.stage!r}{_did_you_mean(dep.stage, by_name)}")
            visit(dep.stage, path + [name])
        state[name] = "done"
        order.append(by_name[name])

    for stage in pipeline.stages:
        visit(stage.name, [])
    return order


def _did_you_mean(word: str, choices: Iterable[str]) -> str:
    close = difflib.get_close_matches(word, list(choices), n=1)
    return f" (did you mean {close[0]!r}?)" if close else ""


def build_params(pipeline: Pipeline, overrides: Mapping[str, Mapping[str, Any]]) -> dict[str, Any]:
    """Each stage's validated Params, defaults updated by ``overrides`` (stage -> field -> value)."""
    names = pipeline.stage_names
    for stage_name in overrides:
        if stage_name not in names:
            raise SetupError(f"-p {stage_name}.…: unknown stage {stage_name!r}{_did_you_mean(stage_name, names)}")
    params = {}
    for stage in pipeline.stages:
        given = dict(overrides.get(stage.name, {}))
        fields = stage.params.model_fields
        for field_name in given:
            if field_name not in fields:
                hint = _did_you_mean(field_name, fields) or f" (it has {', '.join(sorted(fields)) or 'none'})"
                raise SetupError(f"-p {stage.name}.{field_name}: unknown parameter of stage {stage.name!r}{hint}")
        try:
            params[stage.name] = stage.params(**given)
        except ValidationError as exc:
            err = exc.errors()[0]
            loc = ".".join(str(p) for p in err["loc"])
            raise SetupError(f"-p {stage.name}.{loc}={err.get('input')!r}: {err['msg']}") from None
    return params


def merge_params(base: Mapping[str, Mapping[str, Any]], over: Mapping[str, Mapping[str, Any]]) -> dict:
    """``over`` on top of ``base`` per stage and field (stage -> field -> value); neither is changed."""
    merged = {stage: dict(values) for stage, values in base.items()}
    for stage, values in over.items():
        merged.setdefault(stage, {}).update(values)
    return merged


def stage_units(stage: Stage, view: DatasetView) -> list[str | None]:
    """The members of ``view`` that ``stage`` makes a unit for ([None] for a global stage)."""
    if stage.scope == "global":
        return [None]
    return [s for s in view.members if stage.applies is None or stage.applies(view, s)]


def _param_changes(stage: str, old: Mapping, new: Mapping) -> list[str]:
    changes = []
    for name in sorted(set(old) | set(new)):
        if old.get(name, "∅") != new.get(name, "∅"):
            changes.append(f"{stage}.{name} {old.get(name, '∅')}→{new.get(name, '∅')}")
    return changes


def _reasons_for_run(item_prov: dict, record: dict | None, unit: Unit, upstream_items: dict[Unit, "PlanItem"],
                     deps: dict[str, dict[str, tuple[Unit, str]]]) -> list[Reason]:
    if record is None:
        return [Reason("missing", "never computed")]
    old = record.get("provenance", {})
    reasons = []
    if old.get("version") != item_prov["version"]:
        reasons.append(Reason("version", f"code version {old.get('version')}→{item_prov['version']}"))
    if old.get("params") != item_prov["params"]:
        changes = _param_changes(unit.stage, old.get("params") or {}, item_prov["params"])
        reasons.append(Reason("params", "params changed: " + ", ".join(changes)))
    if old.get("inputs") != item_prov["inputs"] or old.get("extra") != item_prov["extra"]:
        changed = sorted(n for n in set(old.get("inputs", {})) | set(item_prov["inputs"])
                         if old.get("inputs", {}).get(n) != item_prov["inputs"].get(n))
        reasons.append(Reason("input", "input changed: " + (", ".join(changed) if changed else "dataset entry")))
    if old.get("deps") != item_prov["deps"]:
        details = []
        for alias, by_member in deps.items():
            for member, (dep_unit, dep_key) in by_member.items():
                if (old.get("deps", {}).get(alias) or {}).get(member) == dep_key:
                    continue
                dep_item = upstream_items.get(dep_unit)
                root = "; ".join(r.detail for r in dep_item.reasons) if dep_item and dep_item.action == "run" else "key changed"
                details.append(f"{dep_unit} ({root})")
        reasons.append(Reason("upstream", "upstream changed: " + ", ".join(details[:3])
                              + (f" and {len(details) - 3} more" if len(details) > 3 else "")))
    return reasons or [Reason("missing", "store absent")]


def build_plan(pipeline: Pipeline, views: Sequence[DatasetView], cache: Cache, selection: Selection) -> list[PlanItem]:
    """Every selected unit, in dependency order, with its key, action and reasons."""
    stages = topological_stages(pipeline)
    for name in selection.only | selection.force:
        if name not in pipeline.stage_names:
            raise SetupError(f"unknown stage {name!r}{_did_you_mean(name, pipeline.stage_names)}")
    digests = FileDigests(cache)
    items: dict[Unit, PlanItem] = {}
    for view in views:
        params = build_params(pipeline, merge_params(getattr(view.entry, "params", None) or {}, selection.overrides))
        units_of = {s.name: stage_units(s, view) for s in stages}
        for stage in stages:
            stage_params = params[stage.name]
            params_json = normalise(stage_params)
            for member in units_of[stage.name]:
                unit = Unit(stage.name, view.name, member)
                deps: dict[str, dict[str, tuple[Unit, str]]] = {}
                for dep in stage.deps:
                    dep_stage = pipeline.stage(dep.stage)
                    if dep.members is not None:
                        dep_members = list(dep.members(view, member))
                    elif dep_stage.scope == "global":
                        dep_members = [None]
                    elif stage.scope == "member":
                        dep_members = [member]
                    else:
                        dep_members = sorted(units_of[dep.stage])
                    entry = {}
                    for dep_member in dep_members:
                        if dep_member not in units_of[dep.stage]:
                            raise SetupError(f"{unit} needs {Unit(dep.stage, view.name, dep_member)}, "
                                             f"which dataset {view.name!r} does not have")
                        dep_unit = Unit(dep.stage, view.name, dep_member)
                        entry[dep_member or GLOBAL_MEMBER] = (dep_unit, items[dep_unit].key)
                    deps[dep.name] = entry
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
                    "deps": {alias: {s: k for s, (_, k) in by_member.items()} for alias, by_member in deps.items()},
                    "inputs": inputs,
                    "extra": normalise(stage.key_extra(view, member, stage_params)) if stage.key_extra else None,
                }
                key = key_of(provenance)
                if stage.name in selection.force:
                    action, reasons = "run", [Reason("forced", "--force " + stage.name)]
                elif cache.is_complete(stage.name, key):
                    action, reasons = "reuse", [Reason("cached", "complete store for this key")]
                elif cache.is_incomplete(stage.name, key):
                    action, reasons = "run", [Reason("corrupt", "incomplete store (no completion record)")]
                elif cache.has_corrupt(stage.name, key):
                    action, reasons = "run", [Reason("corrupt", "damaged store set aside (by verify or a reader)")]
                else:
                    record = cache.read_unit_record(view.name, stage.name, member)
                    action, reasons = "run", _reasons_for_run(provenance, record, unit, items, deps)
                items[unit] = PlanItem(unit, key, action, tuple(reasons), stage_params, deps, provenance)
    digests.save()
    plan = list(items.values())
    if selection.only:
        plan = _restrict_to_targets(plan, selection.only)
    return plan


def _restrict_to_targets(plan: list[PlanItem], only: frozenset[str]) -> list[PlanItem]:
    """Keep the units of the target stages and, transitively, the units they read."""
    by_unit = {item.unit: item for item in plan}
    keep: set[Unit] = set()
    stack = [item.unit for item in plan if item.unit.stage in only]
    while stack:
        unit = stack.pop()
        if unit in keep:
            continue
        keep.add(unit)
        stack.extend(dep_unit for by_member in by_unit[unit].deps.values() for dep_unit, _ in by_member.values())
    return [item for item in plan if item.unit in keep]
