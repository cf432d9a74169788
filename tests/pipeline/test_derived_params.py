"""Dep declarations that shape the plan, on a toy pipeline: ``derive`` (an upstream parameter follows from the
consumer's, plan-wide, and a given value that disagrees is refused before anything runs) and ``keyed_by`` (only the
upstream parameters a consumer reads enter its key).

Toy: per-shape ``gen`` (params k, rows, width) and ``weights`` (params a, b) -> global ``fit`` (profile decides gen.k
and lower bounds on gen.rows and gen.width; ``use`` picks which weight it reads) and per-shape ``probe`` (asks gen.k =
its own k and gen.width >= its own width, where set). gen.width is None by default: the largest bound asked.
"""
from __future__ import annotations

import json
from typing import Literal

import numpy as np
import pytest
from pydantic import Field

from pipeline.api import Workspace
from pipeline.cli import main as engine_main
from pipeline.errors import SetupError
from pipeline.keys import key_of
from pipeline.stage import Dep, Derived, Output, Params, Pipeline, Result, Stage
from tests.pipeline import toy
from tests.pipeline.helpers import plan_actions, toy_log

K_OF = {"small": 4, "big": 8}
ROWS_OF = {"small": 1, "big": 2}
WIDTH_OF = {"small": 2, "big": 3}


class GenParams(Params):
    k: int = Field(4, ge=1)
    rows: int = Field(1, ge=1)
    width: int | None = Field(None, ge=1)


class WeightParams(Params):
    a: float = 1.0
    b: float = 2.0


class FitParams(Params):
    profile: Literal["small", "big"] = "small"
    use: Literal["a", "b", "none"] = "a"


class ProbeParams(Params):
    k: int | None = None
    width: int | None = None


def gen(ctx, params: GenParams) -> Result:
    toy._log("gen", ctx.member)
    return Result({"values": np.arange(params.k * params.rows, dtype=np.float32)})


def weights(ctx, params: WeightParams) -> Result:
    toy._log("weights", ctx.member)
    return Result({"wa": np.full(3, params.a, np.float32), "wb": np.full(3, params.b, np.float32)})


def fit(ctx, params: FitParams) -> Result:
    toy._log("fit", ctx.member)
    gens, ws = ctx.load_all("gen"), ctx.load_all("weights")
    total = sum(float(gens[s]["values"].sum()) for s in gens)
    if params.use != "none":
        total += sum(float(ws[s]["w" + params.use].sum()) for s in ws)
    return Result({"total": np.array([total])})


def probe(ctx, params: ProbeParams) -> Result:
    return Result({"n": np.array([len(ctx.load("gen")["values"])], np.int64)})


def fitted_shapes(view, member) -> list[str]:
    """What fit reads: every shape but those named x... (a dataset of x-shapes gives fit nothing to read)."""
    return [s for s in view.members if not s.startswith("x")]


def weight_read(params: FitParams) -> tuple[str, ...]:
    return {"a": ("a",), "b": ("b",), "none": ()}[params.use]


def same_k(k: int | None) -> int | None:
    return k


def make_pipeline(with_probe: bool = False) -> Pipeline:
    stages = (
        Stage("gen", 1, gen, (Output("values", ("N",), "float32"),), params=GenParams),
        Stage("weights", 1, weights, (Output("wa", ("W",), "float32"), Output("wb", ("W",), "float32")),
              params=WeightParams),
        Stage("fit", 1, fit, (Output("total", (1,), "float64"),), params=FitParams, scope="global",
              deps=(Dep("gen", members=fitted_shapes,
                        derive=(Derived("k", ("profile",), K_OF.get),
                                Derived("rows", ("profile",), ROWS_OF.get, at_least=True),
                                Derived("width", ("profile",), WIDTH_OF.get, at_least=True))),
                    Dep("weights", members=fitted_shapes, keyed_by=weight_read))),
    )
    if with_probe:
        stages += (Stage("probe", 1, probe, (Output("n", (1,), "int64"),), params=ProbeParams,
                         deps=(Dep("gen", derive=(Derived("k", ("k",), same_k),
                                                  Derived("width", ("width",), same_k, at_least=True))),)),)
    return Pipeline(stages=stages, resolve_dataset=toy.resolve, dataset_kinds={"toy": toy.ToyKind})


def _workspace(tmp_path, shapes=None, params=None, with_probe=False) -> Workspace:
    manifest = tmp_path / "toy.yaml"
    entry = {"kind": "toy", "shapes": shapes or {"a": 3, "b": 3}, **({"params": params} if params else {})}
    manifest.write_text(json.dumps({"default": "t", "datasets": {"t": entry}}))
    return Workspace(make_pipeline(with_probe), [manifest], tmp_path / "cache")


def _keys(plan, stage: str) -> list[str]:
    return [i.key for i in plan if i.unit.stage == stage]


BIG = {"fit": {"profile": "big"}, "gen": {"rows": 2}}


def test_a_derived_value_reaches_every_upstream_unit_and_its_key(tmp_path):
    ws = _workspace(tmp_path)
    big = ws.plan(params=BIG)
    gens = [i for i in big if i.unit.stage == "gen"]
    assert [i.params.k for i in gens] == [8, 8]
    assert gens[0].derived == {"k": "fit.profile=big", "width": "fit.profile=big"}
    assert gens[0].to_json()["params"] == {"k": 8, "rows": 2, "width": 3}
    assert gens[0].to_json()["derived"] == gens[0].derived
    assert _keys(big, "gen") != _keys(ws.plan(params={"gen": {"rows": 2}}), "gen")
    # an explicit value equal to the derived one is the same plan, keys included
    assert [i.key for i in ws.plan(params={**BIG, "gen": {"k": 8, "rows": 2}})] == [i.key for i in big]


def test_a_derived_value_is_computed_with_and_names_its_cause_in_the_reason(tmp_path):
    ws = _workspace(tmp_path)
    assert ws.run(scheduler="sync", params={"gen": {"rows": 2}}).ok
    reason = next(i for i in ws.plan(params=BIG) if i.unit.stage == "gen").reasons[0]
    assert reason.kind == "params" and reason.detail == ("params changed: gen.k 4→8 (from fit.profile=big), "
                                                  "gen.width 2→3 (from fit.profile=big)")
    assert ws.run(scheduler="sync", params=BIG).ok
    assert len(ws.open("gen", "t", "a", params=BIG)["values"]) == 16


@pytest.mark.parametrize(("params", "message"), [
    ({"fit": {"profile": "big"}, "gen": {"k": 3}},
     "-p gen.k=3 conflicts with fit.profile=big, which needs gen.k=8"),
    ({"fit": {"profile": "big"}},
     "gen.rows=1 (its default) conflicts with fit.profile=big, which needs gen.rows >= 2"),
    ({"fit": {"profile": "big"}, "gen": {"rows": 1}},
     "-p gen.rows=1 conflicts with fit.profile=big, which needs gen.rows >= 2"),
    ({"probe": {"k": 5}},
     "probe.k=5, which needs gen.k=5, conflicts with fit.profile=small, which needs gen.k=4"),
])
def test_a_disagreeing_value_is_refused_when_the_plan_is_made(tmp_path, params, message):
    ws = _workspace(tmp_path, with_probe=True)
    with pytest.raises(SetupError) as err:
        ws.plan(params=params)
    assert str(err.value) == message


@pytest.mark.parametrize(("params", "width", "cause"), [
    ({}, 2, "fit.profile=small"),
    ({"probe": {"width": 5}}, 5, "probe.width=5"),
    ({"probe": {"width": 1}}, 2, "fit.profile=small"),
    ({"probe": {"width": 5}, "gen": {"width": 7}}, 7, None),
])
def test_an_unset_parameter_takes_the_largest_bound_its_readers_ask(tmp_path, params, width, cause):
    ws = _workspace(tmp_path, with_probe=True)
    gens = [i for i in ws.plan(params=params) if i.unit.stage == "gen"]
    assert {i.params.width for i in gens} == {width}
    assert gens[0].derived.get("width") == cause
    # the value the plan chose, given explicitly, is the same plan
    assert _keys(ws.plan(params={**params, "gen": {"width": width}}), "gen") == [i.key for i in gens]


def test_a_given_value_under_a_readers_bound_is_refused_not_raised(tmp_path):
    ws = _workspace(tmp_path, with_probe=True)
    with pytest.raises(SetupError) as err:
        ws.plan(params={"probe": {"width": 5}, "gen": {"width": 4}})
    assert str(err.value) == "-p gen.width=4 conflicts with probe.width=5, which needs gen.width >= 5"


def test_a_manifest_value_that_disagrees_names_its_file_and_line(tmp_path):
    ws = _workspace(tmp_path, params={"gen": {"k": 5}})
    with pytest.raises(SetupError, match=r"^toy.yaml:1: dataset 't' params gen.k=5 conflicts with fit.profile=small, "
                                         r"which needs gen.k=4$"):
        ws.plan()


def test_the_cli_refuses_a_conflicting_p_with_one_line_and_exit_2(tmp_path, capsys):
    _workspace(tmp_path)
    argv = ["run", "--manifest", str(tmp_path / "toy.yaml"), "--cache", str(tmp_path / "cache"), "--scheduler", "sync",
            "-p", "fit.profile=big", "-p", "gen.k=3"]
    assert engine_main(argv, pipeline=make_pipeline(), shipped_manifest=tmp_path / "toy.yaml", prog="toy") == 2
    err = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
    assert err == ["toy: error: -p gen.k=3 conflicts with fit.profile=big, which needs gen.k=8"]
    assert not (tmp_path / "cache" / "stores").exists() or not any((tmp_path / "cache" / "stores").iterdir())


def test_a_derivation_binds_only_where_the_consumer_reads_the_upstream(tmp_path):
    ws = _workspace(tmp_path, shapes={"xa": 3}, params={"gen": {"k": 5}})
    assert [i.params.k for i in ws.plan() if i.unit.stage == "gen"] == [5]


def test_only_the_upstream_params_a_consumer_reads_enter_its_key(tmp_path, monkeypatch):
    monkeypatch.setenv("TOY_LOG", str(tmp_path / "log"))
    ws = _workspace(tmp_path)
    assert ws.run(scheduler="sync").ok
    unread = ws.plan(params={"weights": {"b": 5.0}}, lazy=False)
    actions = plan_actions(unread)
    assert actions["weights:t/a"] == "run" and actions["fit:t"] == "reuse"
    # the lazy plan: the complete fit protects the weights it does not read from recomputation
    assert plan_actions(ws.plan(params={"weights": {"b": 5.0}}))["weights:t/a"] == "skip"
    read = ws.plan(params={"weights": {"a": 5.0}})
    fit_item = next(i for i in read if i.unit.stage == "fit")
    assert fit_item.action == "run" and fit_item.reasons[0].kind == "upstream"
    assert "weights.a 1.0→5.0" in fit_item.reasons[0].detail
    # reading nothing of it: neither weight changes the key
    none = {"fit": {"use": "none"}}
    assert _keys(ws.plan(params=none), "fit") == _keys(ws.plan(params={**none, "weights": {"a": 3.0, "b": 4.0}}), "fit")
    before = len(toy_log(tmp_path / "log"))
    assert ws.run(scheduler="sync", params={"weights": {"b": 5.0}}).ok
    assert toy_log(tmp_path / "log")[before:] == []  # no result reads the changed weights
    assert ws.run(scheduler="sync", params={"weights": {"b": 5.0}}, only=["weights"]).ok
    assert sorted(toy_log(tmp_path / "log")[before:]) == ["weights a", "weights b"]


def _loaded_keys(item) -> dict:
    """The provenance ``deps`` the key had before keyed_by: the keys of the stores the unit loads."""
    return {alias: {m: k for m, (_, k) in by.items()} for alias, by in item.deps.items()}


def test_keyed_by_keeps_the_old_key_where_the_unread_params_are_at_their_defaults(tmp_path):
    """Stores keyed before a Dep declared keyed_by stay valid: with the unread parameter at its default, every key is
    the one the formula without keyed_by gives."""
    ws = _workspace(tmp_path)
    read = ws.plan(params={"weights": {"a": 7.0}})
    for item in read:
        assert item.key == key_of({**item.provenance, "deps": _loaded_keys(item)})
    unread = next(i for i in ws.plan(params={"weights": {"a": 7.0, "b": 9.0}}) if i.unit.stage == "fit")
    assert unread.provenance["deps"] != _loaded_keys(unread)  # keyed at b's default, loaded at b = 9
    assert unread.key == next(i for i in read if i.unit.stage == "fit").key
