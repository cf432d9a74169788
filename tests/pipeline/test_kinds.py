"""Kinds: a stage that ``reads`` a kind gets one Dep per stage that ``provides`` it (none where the provider has no
unit for the member), rebuilt whenever a Pipeline is made; ``ctx.load_kind`` returns those stores; and
``Workspace.open_many`` opens many stores from one plan."""
import dataclasses

import numpy as np
import pytest

from pipeline import api
from pipeline.errors import SetupError
from pipeline.stage import Dep, Output, Pipeline, Result, Stage
from tests.pipeline import toy
from tests.pipeline.helpers import toy_workspace

ROWS = Output("rows", ("M",), "float64")


def _provider(value: float):
    def compute(ctx, params) -> Result:
        return Result({"rows": np.full(2, value + ctx.dataset.meta[ctx.member]["n"])}, {"value": value})
    return compute


def _only_a(view, member) -> bool:
    return member == "a"


def gather(ctx, params) -> Result:
    stores = ctx.load_kind("rows")
    return Result({"values": np.asarray([v for s in stores for v in s["rows"]], np.float64)},
                  {"providers": [s.attrs["value"] for s in stores]})


ONE = Stage("one", 1, _provider(1.0), (ROWS,), provides=("rows",))
TWO = Stage("two", 1, _provider(2.0), (ROWS,), provides=("rows",), applies=_only_a)
READER = Stage("reader", 1, gather, (Output("values", ("V",), "float64"),), reads=("rows",))


def _pipeline(*stages: Stage) -> Pipeline:
    return Pipeline(stages, toy.resolve, {"toy": toy.ToyKind})


def _workspace(tmp_path, pipeline: Pipeline) -> api.Workspace:
    ws = toy_workspace(tmp_path)
    return api.Workspace(pipeline, ws.manifest_paths, ws.cache.root)


def test_a_reader_gets_one_optional_dep_per_provider(tmp_path):
    ws = _workspace(tmp_path, _pipeline(READER, ONE, TWO))
    assert [d.name for d in ws.pipeline.stage("reader").deps] == ["one", "two"]
    assert ws.run(scheduler="sync").ok
    # b has no unit of ``two``: it reads ``one`` alone
    assert ws.open("reader", "t", "a").attrs["providers"] == [1.0, 2.0]
    assert ws.open("reader", "t", "b").attrs["providers"] == [1.0]
    np.testing.assert_array_equal(ws.open("reader", "t", "a")["values"], [11.0, 11.0, 12.0, 12.0])


def test_the_deps_key_the_reader_as_declared_deps_would(tmp_path):
    declared = dataclasses.replace(READER, reads=(),
                                   deps=(Dep("one"), Dep("two", members=lambda v, m: [m] if m == "a" else [])))
    by_kind = _workspace(tmp_path / "k", _pipeline(READER, ONE, TWO)).plan(only=["reader"])
    by_hand = _workspace(tmp_path / "h", _pipeline(declared, ONE, TWO)).plan(only=["reader"])
    assert [i.key for i in by_kind] == [i.key for i in by_hand]


def test_a_provider_added_later_joins_and_a_removed_one_leaves():
    first = _pipeline(READER, ONE)
    assert [d.name for d in first.stage("reader").deps] == ["one"]
    grown = dataclasses.replace(first, stages=(*first.stages, TWO))
    assert [d.name for d in grown.stage("reader").deps] == ["one", "two"]
    shrunk = dataclasses.replace(grown, stages=tuple(s for s in grown.stages if s.name != "one"))
    assert [d.name for d in shrunk.stage("reader").deps] == ["two"]


def test_a_reader_that_provides_does_not_read_itself():
    both = dataclasses.replace(READER, provides=("rows",))
    assert [d.name for d in _pipeline(both, ONE).stage("reader").deps] == ["one"]
    assert _pipeline(both, ONE).providers("rows") == ["reader", "one"]


def test_a_declared_dep_named_like_a_provider_is_refused():
    clash = dataclasses.replace(READER, deps=(Dep("one"),))
    with pytest.raises(SetupError, match=r"^stage 'reader' reads kind 'rows' from stage 'one' and also declares a "
                                         r"dependency named 'one'$"):
        _pipeline(clash, ONE)


def test_load_kind_of_an_unread_kind_names_what_is_read(tmp_path):
    def asks(ctx, params):
        ctx.load_kind("other")

    ws = _workspace(tmp_path, _pipeline(dataclasses.replace(READER, compute=asks), ONE))
    report = ws.run(scheduler="sync", keep_going=True)
    assert "does not read kind 'other'; it reads: ['rows']" in report.failures[0].error


def test_open_many_makes_one_plan(tmp_path, monkeypatch):
    ws = toy_workspace(tmp_path)
    assert ws.run(scheduler="sync").ok
    gen_b = ws.open("gen", "t", "b")["values"]
    plans = []
    real = api.build_plan
    monkeypatch.setattr(api, "build_plan", lambda *a: plans.append(1) or real(*a))
    stores = ws.open_many("double", "t")
    assert sorted(stores) == ["a", "b", "c"] and len(plans) == 1
    np.testing.assert_array_equal(stores["b"]["values"], gen_b * 2)
    plan = ws.plan(["t"], only=["double"])
    assert len(ws.open_many("gen", "t", ["a", "c"], plan=plan)) == 2 and len(plans) == 2  # the given plan, reused
    with pytest.raises(SetupError, match=r"stage 'double' has no unit for member 'z' in 't'"):
        ws.open_many("double", "t", ["z"], plan=plan)
