"""``Dep(when=...)``: a Dep taken only under some of the consumer's params is absent otherwise (no members, no key
entry, no closure), so adding it leaves the other settings' keys unchanged; ``Stage(on_demand=True)``: a stage with
only the units a taken Dep reads, none when nobody asks; ``Stage(retired_params=...)``: a parameter moved away keys
as the constant its stores were made with.

Toy: gen -> consumer (per shape; ``mode=extra`` also reads the on-demand ``extra`` of the same shape) -> the toy's
double and total beside it."""
from __future__ import annotations

import dataclasses
from typing import Literal

import numpy as np
import pytest
from pydantic import Field

from pipeline.api import Workspace
from pipeline.errors import SetupError
from pipeline.stage import Dep, Output, Params, Pipeline, Result, Retired, Stage
from tests.pipeline import toy
from tests.pipeline.helpers import toy_workspace
from tests.pipeline.test_plan_closure import assert_restricted_plans_match

VALUES = Output("values", ("N", 3), "float32")
COMPUTED: list[str] = []


class ConsumerParams(Params):
    mode: Literal["plain", "extra"] = "plain"


def _extra(ctx, params) -> Result:
    COMPUTED.append(f"extra {ctx.member}")
    return Result({"values": ctx.load("gen")["values"] + 100})


def _consumer(ctx, params: ConsumerParams) -> Result:
    values = ctx.load("gen")["values"]
    if params.mode == "extra":
        values = values + ctx.load("extra")["values"]
    return Result({"values": values})


def _uses_extra(params: ConsumerParams) -> bool:
    return params.mode == "extra"


def _pipeline(conditional: bool) -> Pipeline:
    """The toy plus ``consumer``; with ``conditional`` also the on-demand ``extra`` and consumer's Dep on it."""
    base = toy.make_pipeline()
    deps = (Dep("gen"), Dep("extra", when=_uses_extra)) if conditional else (Dep("gen"),)
    added = [Stage("consumer", 1, _consumer, (VALUES,), params=ConsumerParams, deps=deps)]
    if conditional:
        added.append(Stage("extra", 1, _extra, (VALUES,), deps=(Dep("gen"),), on_demand=True))
    return dataclasses.replace(base, stages=base.stages + tuple(added))


def _workspace(tmp_path, conditional: bool = True) -> Workspace:
    ws = toy_workspace(tmp_path)
    return Workspace(_pipeline(conditional), ws.manifest_paths, ws.cache.root)


def _keys(plan) -> dict[str, str]:
    return {str(i.unit): i.key for i in plan}


EXTRA = {"consumer": {"mode": "extra"}}


def test_a_dep_not_taken_is_absent_and_its_on_demand_stage_has_no_units(tmp_path):
    ws, without = _workspace(tmp_path), _workspace(tmp_path, conditional=False)
    plan = ws.plan()
    assert not [i for i in plan if i.unit.stage == "extra"]
    # the same keys as a pipeline without the Dep (and without the stage)
    assert _keys(plan) == _keys(without.plan())
    assert all("extra" not in i.deps and "extra" not in i.provenance["deps"] for i in plan)
    assert ws.plan(only=["extra"]) == []
    COMPUTED.clear()
    assert ws.run(scheduler="sync").ok and COMPUTED == []
    assert ws.status()["extra"] == {}


def test_a_taken_dep_gives_its_on_demand_stage_the_units_it_reads(tmp_path):
    ws = _workspace(tmp_path)
    plain, taken = _keys(ws.plan()), ws.plan(params=EXTRA)
    assert sorted(str(i.unit) for i in taken if i.unit.stage == "extra") == ["extra:t/a", "extra:t/b", "extra:t/c"]
    changed = {u for u, k in _keys(taken).items() if plain.get(u) != k}
    assert changed == {"extra:t/a", "extra:t/b", "extra:t/c", "consumer:t/a", "consumer:t/b", "consumer:t/c"}
    consumer = next(i for i in taken if str(i.unit) == "consumer:t/a")
    assert consumer.provenance["deps"]["extra"] == {"a": _keys(taken)["extra:t/a"]}
    COMPUTED.clear()
    assert ws.run(params=EXTRA, scheduler="sync").ok
    assert sorted(COMPUTED) == ["extra a", "extra b", "extra c"]
    gen = ws.open("gen", "t", "a")["values"]
    np.testing.assert_array_equal(ws.open("consumer", "t", "a", params=EXTRA)["values"], 2 * gen + 100)
    # another consumer setting that still reads it reuses the stores; going back to plain computes nothing new
    assert {i.action for i in ws.plan(params=EXTRA) if i.unit.stage == "extra"} == {"reuse"}
    COMPUTED.clear()
    assert ws.run(scheduler="sync").ok and COMPUTED == []


@pytest.mark.parametrize("params", [None, EXTRA])
def test_a_restricted_plan_is_the_full_plan_of_its_closure_with_conditional_deps(tmp_path, params):
    ws = _workspace(tmp_path)
    assert_restricted_plans_match(ws, params=params)
    assert ws.run(only=["consumer"], params=params, scheduler="sync").ok
    assert_restricted_plans_match(ws, params=params)
    assert_restricted_plans_match(ws, params={**(params or {}), "gen": {"scale": 2.0}}, force=["gen"])


class GenWithoutSleep(Params):
    scale: float = Field(1.0, gt=0)
    rows: int = Field(1, ge=1)


def test_a_retired_parameter_keys_as_the_constant_it_was(tmp_path):
    ws = _workspace(tmp_path)
    base = ws.pipeline
    gen = base.stage("gen")
    retired = dataclasses.replace(gen, params=GenWithoutSleep, retired_params={"sleep": Retired(0.0, "nap.length")})
    moved = dataclasses.replace(base, stages=tuple(retired if s.name == "gen" else s for s in base.stages))
    after = Workspace(moved, ws.manifest_paths, ws.cache.root)
    for params in (None, {"gen": {"scale": 2.0}}, EXTRA):
        assert _keys(after.plan(params=params)) == _keys(ws.plan(params=params))
    with pytest.raises(SetupError,
                       match=r"^-p gen.sleep: stage 'gen' no longer takes 'sleep'; set nap.length instead$"):
        after.plan(params={"gen": {"sleep": 1.0}})
    with pytest.raises(SetupError, match="'scale' is both a parameter and a retired parameter"):
        dataclasses.replace(gen, retired_params={"scale": Retired(1.0)})
