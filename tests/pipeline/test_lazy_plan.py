"""The lazy plan on the toy pipeline (gen -> double -> total): a missing store runs only if it is a target or a
unit that runs reads it, so a complete result protects its inputs from recomputation."""
import shutil

import pytest

from pipeline.screens import plan_counts
from tests.pipeline.helpers import complete_store_dirs, plan_actions, toy_log, toy_workspace


@pytest.fixture
def ws(tmp_path, monkeypatch):
    monkeypatch.setenv("TOY_LOG", str(tmp_path / "log"))
    ws = toy_workspace(tmp_path)
    assert ws.run(scheduler="sync").ok
    return ws


def _drop(ws, stage, key=None):
    """Delete the complete stores of ``stage`` (or the one for ``key``) straight from disk."""
    for path in complete_store_dirs(ws.cache.root, stage):
        if key is None or path.name == f"{key}.zarr":
            shutil.rmtree(path)


def _keys(plan):
    return {str(i.unit): i.key for i in plan}


def test_deleted_inputs_of_complete_results_are_not_needed(ws, tmp_path):
    _drop(ws, "gen")
    plan = ws.plan()
    assert plan_actions(plan) == {"gen:t/a": "skip", "gen:t/b": "skip", "gen:t/c": "skip", "double:t/a": "reuse",
                                  "double:t/b": "reuse", "double:t/c": "reuse", "total:t": "reuse"}
    skipped = next(i for i in plan if i.unit.stage == "gen")
    assert [r.kind for r in skipped.reasons] == ["unneeded", "missing"]  # the store's own state stays visible
    assert plan_counts(plan) == "0 to run, 4 to reuse, 3 not needed"
    report = ws.run(scheduler="sync")
    assert report.ok and len(toy_log(tmp_path / "log")) == 7  # nothing computed
    assert {r.status for r in report.results if r.unit.stage == "gen"} == {"unneeded"}
    assert complete_store_dirs(ws.cache.root, "gen") == []
    assert ws.status()["gen"]["missing"] == 3  # status still shows what is absent


def test_a_unit_that_runs_pulls_in_exactly_the_inputs_it_reads(ws, tmp_path):
    keys = _keys(ws.plan())
    _drop(ws, "gen")
    _drop(ws, "double", keys["double:t/a"])
    _drop(ws, "total")
    assert plan_actions(ws.plan()) == {"gen:t/a": "run", "gen:t/b": "skip", "gen:t/c": "skip",
                                       "double:t/a": "run", "double:t/b": "reuse", "double:t/c": "reuse",
                                       "total:t": "run"}
    log = tmp_path / "log"
    before = len(toy_log(log))
    assert ws.run(scheduler="sync").ok
    assert sorted(toy_log(log)[before:]) == ["double a", "gen a", "total None"]


def test_only_names_the_targets(ws):
    keys = _keys(ws.plan())
    _drop(ws, "gen")
    actions = plan_actions(ws.plan(only=["gen"]))
    assert set(actions.values()) == {"run"}  # a target runs whoever reads it
    _drop(ws, "double", keys["double:t/b"])
    actions = plan_actions(ws.plan(only=["double"]))
    assert actions == {"gen:t/a": "skip", "gen:t/b": "run", "gen:t/c": "skip", "double:t/a": "reuse",
                       "double:t/b": "run", "double:t/c": "reuse"}


def test_a_forced_unit_runs_and_needs_its_inputs(ws, tmp_path):
    _drop(ws, "gen")
    actions = plan_actions(ws.plan(force=["double"]))
    assert {a for u, a in actions.items() if u.startswith(("gen", "double"))} == {"run"}
    assert actions["total:t"] == "reuse"


def test_plans_made_together_keep_their_own_targets(ws):
    _drop(ws, "gen")
    gen_plan, total_plan = ws.plan_many(None, [(["gen"], None), (["total"], None)])
    assert {i.action for i in gen_plan} == {"run"}
    assert {i.action for i in total_plan if i.unit.stage == "gen"} == {"skip"}


def test_gc_keeping_results_only_recomputes_nothing_until_a_runner_needs_them(ws, tmp_path):
    removed = ws.gc(keep_stages=["total"])
    assert complete_store_dirs(ws.cache.root, "gen") == complete_store_dirs(ws.cache.root, "double") == []
    assert len(removed) == 6 and len(complete_store_dirs(ws.cache.root, "total")) == 1
    log = tmp_path / "log"
    before = len(toy_log(log))
    assert set(plan_actions(ws.plan()).values()) == {"skip", "reuse"}
    assert ws.run(scheduler="sync").ok and len(toy_log(log)) == before
    # once a unit that runs reads them, exactly what it reads is recomputed
    assert ws.run(scheduler="sync", force=["double"]).ok
    assert sorted(toy_log(log)[before:]) == ["double a", "double b", "double c", "gen a", "gen b", "gen c"]


def test_gc_refuses_an_unknown_stage(ws):
    from pipeline.errors import SetupError

    with pytest.raises(SetupError, match="gc --keep nope: unknown stage"):
        ws.gc(keep_stages=["nope"])
