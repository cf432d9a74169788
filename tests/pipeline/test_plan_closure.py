"""``plan(only=...)`` builds only the targets' closure (their units and, transitively, the units those read), and
gives each of those units exactly the key, action and reasons it has in the plan of every stage; ``plan_many`` gives
each setting the plan ``plan`` would, from one look at the cache.

Toys: the linear gen -> double -> total (tests.pipeline.toy), and test_derived_params' gen / weights -> fit (reads
the shapes not named x..., derives gen.k from its profile) and probe (per shape, reads gen)."""
from __future__ import annotations

import json
import os
import shutil

import pytest

from pipeline.api import Workspace
from pipeline.graph import PlanItem
from pipeline.needs import lazy_plan
from tests.pipeline import test_derived_params as derived_toy
from tests.pipeline.helpers import complete_store_dirs, toy_workspace


def closure_of(plan: list[PlanItem], targets: set[str]) -> list[PlanItem]:
    """The items of ``plan`` that the units of ``targets`` need: theirs and, transitively, those they read."""
    by_unit = {item.unit: item for item in plan}
    keep, stack = set(), [item.unit for item in plan if item.unit.stage in targets]
    while stack:
        unit = stack.pop()
        if unit not in keep:
            keep.add(unit)
            stack.extend(dep for by_member in by_unit[unit].deps.values() for dep, _ in by_member.values())
    return [item for item in plan if item.unit in keep]


def described(plan: list[PlanItem]) -> list[tuple]:
    """What a plan says of each unit, in its order: unit, key, action, reasons, params and derivations."""
    return [(str(i.unit), i.key, i.action, i.reasons, json.dumps(i.to_json(), sort_keys=True)) for i in plan]


def assert_restricted_plans_match(ws: Workspace, datasets=None, params=None, force=()) -> None:
    """The closure property, on plans before the lazy pass (which then differs by its targets alone)."""
    full = ws.plan(datasets, force=force, params=params, lazy=False)
    stages = [s.name for s in ws.pipeline.stages]
    for targets in [[s] for s in stages] + [stages[:2], stages]:
        restricted = ws.plan(datasets, only=targets, force=force, params=params, lazy=False)
        assert described(restricted) == described(closure_of(full, set(targets))), targets
        lazy = ws.plan(datasets, only=targets, force=force, params=params)
        assert described(lazy) == described(lazy_plan(restricted, frozenset(targets))), targets


def _derived_workspace(tmp_path) -> Workspace:
    return derived_toy._workspace(tmp_path, shapes={"a": 3, "b": 3, "x1": 3}, with_probe=True)


def test_a_restricted_plan_is_the_full_plan_of_its_closure_on_the_linear_toy(tmp_path):
    ws = toy_workspace(tmp_path)
    assert_restricted_plans_match(ws)  # nothing cached: every unit missing
    assert ws.run(only=["double"], scheduler="sync").ok
    assert_restricted_plans_match(ws)  # gen and double reused, total missing
    assert_restricted_plans_match(ws, params={"gen": {"scale": 2.0}})  # params changed: the reason names them
    assert_restricted_plans_match(ws, force=["double"])


def test_a_restricted_plan_reads_only_its_closure_and_keeps_the_plan_wide_derivation(tmp_path):
    ws = _derived_workspace(tmp_path)
    params = derived_toy.BIG  # fit.profile=big derives gen.k=8 for every gen unit
    assert_restricted_plans_match(ws, params=params)
    fit_closure = {str(i.unit) for i in ws.plan(only=["fit"], params=params)}
    assert fit_closure == {"gen:t/a", "gen:t/b", "weights:t/a", "weights:t/b", "fit:t"}  # not x1's
    # gen's own plan holds fit's derivation although fit is outside gen's closure: the same keys as the full plan
    gen_only = ws.plan(only=["gen"], params=params)
    full = ws.plan(params=params)
    assert [i.key for i in gen_only] == [i.key for i in full if i.unit.stage == "gen"]
    assert {i.params.k for i in gen_only} == {8} and all("fit.profile=big" in i.derived["k"] for i in gen_only)
    assert ws.run(only=["probe"], params=params, scheduler="sync").ok
    assert_restricted_plans_match(ws, params=params)
    assert_restricted_plans_match(ws, params={**params, "weights": {"b": 5.0}})  # a param fit does not read


def test_a_restricted_plan_reports_damaged_and_incomplete_stores_like_the_full_plan(tmp_path):
    ws = toy_workspace(tmp_path)
    assert ws.run(scheduler="sync").ok
    gen_a, gen_b = (next(i for i in ws.plan() if str(i.unit) == f"gen:t/{m}") for m in "ab")
    # a store set aside (as verify does) and one whose completion record is gone
    store_a = ws.cache.store_path("gen", gen_a.key)
    os.rename(store_a, store_a.with_name(store_a.name + ".corrupt-1"))
    (ws.cache.store_path("gen", gen_b.key) / "_complete.json").unlink()
    reasons = {str(i.unit): i.reasons[0].detail for i in ws.plan(only=["gen"]) if i.action == "run"}
    assert reasons == {"gen:t/a": "damaged store set aside (by verify or a reader)",
                       "gen:t/b": "incomplete store (no completion record)"}
    assert_restricted_plans_match(ws)


@pytest.mark.parametrize("force", [(), ("gen",)])
def test_plan_many_gives_each_setting_its_own_plan(tmp_path, force):
    ws = _derived_workspace(tmp_path)
    assert ws.run(only=["fit"], params=derived_toy.BIG, scheduler="sync").ok
    settings = [(["fit"], derived_toy.BIG), (["fit"], {}), (["probe"], {"probe": {"k": 4}}),
                (["fit"], {**derived_toy.BIG, "weights": {"b": 7.0}}), ((), derived_toy.BIG), (["fit"], {})]
    together = ws.plan_many(None, settings, force=force)
    assert [described(p) for p in together] == [described(ws.plan(None, only, force, params))
                                                for only, params in settings]


def test_plan_many_plans_a_unit_shared_by_settings_once(tmp_path, monkeypatch):
    from pipeline import graph

    ws, calls, real = _derived_workspace(tmp_path), [], graph._plan_item

    def counted(pipeline, stage, view, unit, *args):
        calls.append(str(unit))
        return real(pipeline, stage, view, unit, *args)

    monkeypatch.setattr(graph, "_plan_item", counted)
    plans = ws.plan_many(None, [(["fit"], {"fit": {"use": u}}) for u in ("a", "b", "none")])
    # gen and weights of a and b once; fit once per setting (its own params differ)
    assert sorted(calls) == sorted(["gen:t/a", "gen:t/b", "weights:t/a", "weights:t/b"] + ["fit:t"] * 3)
    assert len({i.key for p in plans for i in p if i.unit.stage == "fit"}) == 3


def test_a_store_published_after_the_plan_is_read_as_it_was_when_planned(tmp_path):
    """The plan is a snapshot of the cache: the runner checks each store again before computing its unit."""
    ws = toy_workspace(tmp_path)
    plan = ws.plan(only=["gen"])
    assert {i.action for i in plan} == {"run"}
    other = toy_workspace(tmp_path / "other")
    assert other.run(only=["gen"], scheduler="sync").ok
    for store in complete_store_dirs(other.cache.root, "gen"):
        shutil.copytree(store, ws.cache.root / "stores" / "gen" / store.name)
    report = ws.run(plan=plan, scheduler="sync")
    assert {r.status for r in report.results} == {"reused"}
