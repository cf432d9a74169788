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


def lazy_plan(plan: Sequence[PlanItem], only: frozenset[str],
              on_remote: Callable[[PlanItem], str | None] | None = None) -> list[PlanItem]:
    """``plan`` (in dependency order) with every ``run`` item that no result needs turned into ``skip``, and, where
    ``on_remote(item)`` names a remote holding its store, a needed one into ``pull``. Items are replaced, never
    changed in place: one item may be shared by several selections' plans, whose targets differ."""
    readers: dict[Unit, list[Unit]] = {}
    for item in plan:
        for by_member in item.deps.values():
            for dep_unit, _ in by_member.values():
                readers.setdefault(dep_unit, []).append(item.unit)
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
