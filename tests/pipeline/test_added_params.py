"""``added_field``: a parameter added to a stage whose stores exist enters the key only when set, so every store
keyed before it keeps its key; ``Dep(select=...)``: the upstream members a unit reads chosen by its own params (the
plan, the closure, the key and what is computed hold only those); ``Stage(reads_from=...)``: a reader of a kind that
leaves some providers out, which then neither enter its key nor compute for it.

Toy: gen -> double (per shape) -> total (global, over the shapes ``total.only`` names, default all)."""
from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
from pydantic import Field

from pipeline.api import Workspace
from pipeline.errors import SetupError
from pipeline.stage import Dep, Output, Params, Pipeline, Result, Stage, added_field
from tests.pipeline import toy
from tests.pipeline.helpers import toy_workspace


class TotalParams(Params):
    only: tuple[str, ...] | None = added_field(None, description="the shapes to sum (None: all)")


class PlainTotalParams(Params):
    only: tuple[str, ...] | None = Field(None)


def _chosen(view, member, params) -> list[str]:
    return [m for m in view.members if params.only is None or m in params.only]


def _with_total(params: type[Params], select: bool) -> Pipeline:
    base = toy.make_pipeline()
    total = base.stage("total")
    dep = Dep("double", select=_chosen) if select else Dep("double")
    stages = tuple(dataclasses.replace(total, params=params, deps=(dep,)) if s.name == "total" else s
                   for s in base.stages)
    return dataclasses.replace(base, stages=stages)


def _workspace(tmp_path: Path, pipeline: Pipeline) -> Workspace:
    ws = toy_workspace(tmp_path)
    return Workspace(pipeline, ws.manifest_paths, ws.cache.root)


def _keys(plan) -> dict[str, str]:
    return {str(i.unit): i.key for i in plan}


def test_an_added_field_at_its_default_keeps_every_key_and_set_changes_the_key(tmp_path):
    before = _keys(toy_workspace(tmp_path / "before").plan())
    ws = _workspace(tmp_path / "after", _with_total(TotalParams, select=True))
    assert _keys(ws.plan()) == before
    assert _keys(ws.plan(params={"total": {"only": None}})) == before  # given at its default: the same
    assert "only" not in next(i for i in ws.plan() if i.unit.stage == "total").provenance["params"]
    plan = ws.plan(params={"total": {"only": ["a", "b"]}})
    chosen = _keys(plan)
    assert chosen["total:t"] != before["total:t"]
    assert {u: k for u, k in chosen.items() if u != "total:t"} == {u: k for u, k in before.items() if u != "total:t"}
    assert next(i for i in plan if i.unit.stage == "total").provenance["params"] == {"only": ["a", "b"]}


def test_a_plain_field_added_changes_the_key_the_marker_is_what_keeps_it(tmp_path):
    before = _keys(toy_workspace(tmp_path / "before").plan())
    plain = _keys(_workspace(tmp_path / "after", _with_total(PlainTotalParams, select=False)).plan())
    assert plain["total:t"] != before["total:t"]


def test_select_reads_only_the_named_members_and_computes_only_them(tmp_path, monkeypatch):
    log = tmp_path / "log.txt"
    monkeypatch.setenv("TOY_LOG", str(log))
    ws = _workspace(tmp_path, _with_total(TotalParams, select=True))
    params = {"total": {"only": ["b"]}}
    plan = ws.plan(only=["total"], params=params)
    assert {str(i.unit) for i in plan} == {"gen:t/b", "double:t/b", "total:t"}
    total = next(i for i in plan if i.unit.stage == "total")
    assert list(total.deps["double"]) == ["b"] and list(total.provenance["deps"]["double"]) == ["b"]
    assert ws.run(only=["total"], params=params, scheduler="sync").ok
    assert sorted(log.read_text().split("\n")[:-1]) == ["double b", "gen b", "total None"]
    np.testing.assert_array_equal(ws.open("total", "t", params=params)["sums"],
                                  [ws.open("double", "t", "b")["values"].sum()])


def test_a_dep_takes_members_or_select_not_both():
    with pytest.raises(SetupError, match="dependency on 'double': give members or select, not both"):
        Dep("double", members=lambda view, member: [], select=_chosen)


ROWS = Output("rows", ("M",), "float64")


def _provider(value: float):
    def compute(ctx, params) -> Result:
        return Result({"rows": np.full(2, value)}, {"value": value})
    return compute


class ReaderParams(Params):
    skip: tuple[str, ...] = ()


def _gather(ctx, params) -> Result:
    stores = ctx.load_kind("rows")
    return Result({"values": np.asarray([v for s in stores for v in s["rows"]], np.float64)},
                  {"providers": [s.attrs["value"] for s in stores]})


def _reads_from(params: ReaderParams, provider: str) -> bool:
    return provider not in params.skip


def test_reads_from_leaves_a_provider_out_of_the_key_and_the_run(tmp_path):
    one = Stage("one", 1, _provider(1.0), (ROWS,), provides=("rows",))
    two = Stage("two", 1, _provider(2.0), (ROWS,), provides=("rows",))
    reader = Stage("reader", 1, _gather, (Output("values", ("V",), "float64"),), params=ReaderParams,
                   reads=("rows",), reads_from=_reads_from)
    ws = _workspace(tmp_path, Pipeline((reader, one, two), toy.resolve, {"toy": toy.ToyKind}))
    params = {"reader": {"skip": ["two"]}}
    plan = ws.plan(only=["reader"], params=params)
    assert {i.unit.stage for i in plan} == {"reader", "one"}
    assert all(set(i.provenance["deps"]) == {"one"} for i in plan if i.unit.stage == "reader")
    assert ws.run(only=["reader"], params=params, scheduler="sync").ok
    assert ws.open("reader", "t", "a", params=params).attrs["providers"] == [1.0]
    assert ws.run(only=["reader"], scheduler="sync").ok
    assert ws.open("reader", "t", "a").attrs["providers"] == [1.0, 2.0]
