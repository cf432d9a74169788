"""Which of a plan's missing units a result needs: the lazy pass over a built plan.

A unit whose store is missing runs only if it is a target or a unit that computes reads it; otherwise it is
``skip`` (reason ``unneeded``) and nothing computes it. The targets are the selection's ``only`` stages, or without
``only`` the units no other unit of the plan reads (the plan's final results). A complete store therefore protects
its inputs: deleting the kNN stores under complete predictions schedules nothing.

A needed missing unit whose store a remote holds is ``pull`` (reason ``remote``): fetched, not computed, so it
needs none of its own upstream units. Forced units always compute. Item reasons keep the store's own state after
the first (``unneeded`` / ``remote``) reason, so ``status`` still tells missing from stale.
"""
from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence

from pipeline.graph import PlanItem, Reason, Unit

UNNEEDED, REMOTE = "unneeded", "remote"


def store_reason(item: PlanItem) -> Reason:
    """The reason that describes the unit's store itself (missing, params, ...), past an ``unneeded`` or ``remote``
    reason the lazy pass put first."""
    return next((r for r in item.reasons if r.kind not in (UNNEEDED, REMOTE)), item.reasons[0])


def _readers(plan: Sequence[PlanItem]) -> dict[Unit, list[Unit]]:
    """unit -> the plan's units that read its store."""
    readers: dict[Unit, list[Unit]] = {}
    for item in plan:
        for by_member in item.deps.values():
            for dep_unit, _ in by_member.values():
                readers.setdefault(dep_unit, []).append(item.unit)
    return readers


def lazy_plan(plan: Sequence[PlanItem], only: frozenset[str],
              on_remote: Callable[[PlanItem], str | None] | None = None) -> list[PlanItem]:
    """``plan`` (in dependency order) with every ``run`` item that no result needs turned into ``skip``, and, where
    ``on_remote(item)`` names a remote holding its store, a needed one into ``pull``. Items are replaced, never
    changed in place: one item may be shared by several selections' plans, whose targets differ."""
    readers = _readers(plan)
    computes: set[Unit] = set()
    out: dict[Unit, PlanItem] = {}
    for item in reversed(plan):
        if item.action != "run":
            out[item.unit] = item
            continue
        target = item.unit.stage in only if only else item.unit not in readers
        reader = next((u for u in readers.get(item.unit, ()) if u in computes), None)
        if item.forced:
            computes.add(item.unit)
            out[item.unit] = item
        elif not target and reader is None:
            why = Reason(UNNEEDED, "not needed: no unit that runs reads it" if item.unit in readers
                         else "not needed: not a target of this selection")
            out[item.unit] = dataclasses.replace(item, action="skip", reasons=(why, *item.reasons))
        elif on_remote is not None and (remote := on_remote(item)) is not None:
            out[item.unit] = dataclasses.replace(item, action="pull",
                                                 reasons=(Reason(REMOTE, f"on remote {remote}"), *item.reasons))
        else:
            computes.add(item.unit)
            out[item.unit] = item
    return [out[item.unit] for item in plan]


def recovery_plan(plan: Sequence[PlanItem], done: set[Unit], broken: set[Unit],
                  complete: Callable[[PlanItem], bool]) -> list[PlanItem]:
    """The plan of a run's next pass, after some of its units found an input damaged and set it aside.

    ``done``: the units the last pass computed or pulled (now reused); ``broken``: the units that failed for
    another reason, which the pass leaves as they ended, with every unit downstream of them; ``complete(item)``:
    whether the item's store is complete now. The pass redoes every other unit the last one ran or pulled, and
    computes a store that is missing now (one set aside, or one the lazy plan skipped) where a unit it runs reads
    it. Everything else is ``skip``."""
    blocked: set[Unit] = set()
    for item in plan:
        if item.unit in broken or any(u in blocked for by_member in item.deps.values() for u, _ in by_member.values()):
            blocked.add(item.unit)
    redo = {item.unit for item in plan if item.action in ("run", "pull") and item.unit not in done | blocked}
    readers = _readers(plan)
    computes: set[Unit] = set()
    out: dict[Unit, PlanItem] = {}
    for item in reversed(plan):
        present = complete(item)  # a file-system look per store: once
        needed = item.unit in redo or (item.unit not in blocked and not present
                                       and any(u in computes for u in readers.get(item.unit, ())))
        if item.unit in done or (item.action == "reuse" and present):
            out[item.unit] = item if item.action == "reuse" else dataclasses.replace(item, action="reuse")
        elif needed:
            computes.add(item.unit)
            if item.action in ("run", "pull"):
                out[item.unit] = item
            else:
                why = Reason("corrupt", "damaged store, set aside") if item.action == "reuse" else item.reasons[0]
                out[item.unit] = dataclasses.replace(item, action="run", reasons=(why,))
        else:
            out[item.unit] = dataclasses.replace(item, action="skip", reasons=(
                Reason(UNNEEDED, "not needed: no unit that runs reads it"), *item.reasons))
    return [out[item.unit] for item in plan]
