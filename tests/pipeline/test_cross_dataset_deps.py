"""A Dep that reads another dataset's units (``Dep.dataset``), on a toy pipeline: a model fitted on dataset A scores
the shapes of dataset B.

Toy: per-shape ``gen`` (params k, scale); global ``fit`` on a dataset's ``f*`` shapes (only a dataset that has
some gets a unit; ``profile`` decides gen.k there); per-shape ``score`` on the other shapes, reading ``fit`` of
dataset ``score.model`` (None or its own name: its own) and asking gen.k of ``fit.profile`` (a field of another
stage); a dataset without ``f*`` shapes and no ``model`` has no score units (``Stage.enabled``).
"""
from __future__ import annotations

import json
from typing import Literal

import numpy as np
import pytest
from pydantic import Field

from pipeline.api import Workspace
from pipeline.errors import SetupError
from pipeline.stage import Dep, Derived, Output, Params, Pipeline, Result, Stage
from tests.pipeline import toy
from tests.pipeline.helpers import toy_log

K_OF = {"small": 2, "big": 4}


class GenParams(Params):
    k: int = Field(2, ge=1)
    scale: float = 1.0


class FitParams(Params):
    profile: Literal["small", "big"] = "small"
    seed: int = 0


class ScoreParams(Params):
    model: str | None = None


def gen(ctx, params: GenParams) -> Result:
    toy._log("gen", f"{ctx.dataset.name}/{ctx.member}")
    return Result({"values": np.full(params.k, params.scale * ctx.dataset.meta[ctx.member]["n"], np.float32)})


def fit(ctx, params: FitParams) -> Result:
    toy._log("fit", ctx.dataset.name)
    total = sum(float(store["values"].sum()) for store in ctx.load_all("gen").values()) + params.seed
    return Result({"total": np.array([total])})


def score(ctx, params: ScoreParams) -> Result:
    toy._log("score", f"{ctx.dataset.name}/{ctx.member}")
    values = ctx.load("gen")["values"]
    return Result({"score": np.array([float(values.sum()) * float(ctx.load("fit")["total"][0])])})


def fitted(view, member) -> list[str]:
    return [s for s in view.members if s.startswith("f")]


def make_pipeline() -> Pipeline:
    stages = (
        Stage("gen", 1, gen, (Output("values", ("N",), "float32"),), params=GenParams),
        Stage("fit", 1, fit, (Output("total", (1,), "float64"),), params=FitParams, scope="global",
              applies=lambda view, member: bool(fitted(view, member)),
              deps=(Dep("gen", members=fitted, derive=(Derived("k", ("profile",), K_OF.get),)),)),
        Stage("score", 1, score, (Output("score", (1,), "float64"),), params=ScoreParams,
              applies=lambda view, member: not member.startswith("f"),
              enabled=lambda view, params: params.model is not None or bool(fitted(view, None)),
              in_dataset=lambda view, params: ScoreParams() if params.model == view.name else params,
              deps=(Dep("gen", derive=(Derived("k", ("fit.profile",), K_OF.get),)),
                    Dep("fit", dataset=lambda params: params.model))),
    )
    return Pipeline(stages=stages, resolve_dataset=toy.resolve, dataset_kinds={"toy": toy.ToyKind})


def _workspace(tmp_path) -> Workspace:
    manifest = tmp_path / "toy.yaml"
    manifest.write_text(json.dumps({"default": "a", "datasets": {
        "a": {"kind": "toy", "shapes": {"f1": 1, "f2": 2, "t1": 3}},
        "b": {"kind": "toy", "shapes": {"u1": 5, "u2": 7}},
        "c": {"kind": "toy", "shapes": {"v1": 11}, "params": {"score": {"model": "a"}}},
    }}))
    return Workspace(make_pipeline(), [manifest], tmp_path / "cache")


def _keys(plan) -> dict[str, str]:
    return {str(i.unit): i.key for i in plan}


ON_B = {"score": {"model": "a"}}


def test_a_test_dataset_reads_the_other_datasets_model_with_the_same_key(tmp_path):
    ws = _workspace(tmp_path)
    own, cross = _keys(ws.plan(["a"])), _keys(ws.plan(["b"], params=ON_B))
    # B's plan holds A's fit and what it reads, with A's own keys: adding a test dataset never refits
    assert {u for u in cross if u.startswith(("fit", "gen:a"))} == {"fit:a", "gen:a/f1", "gen:a/f2"}
    assert all(cross[u] == own[u] for u in cross if u.endswith(("fit:a", "f1", "f2")))
    assert "fit:b" not in cross and sorted(u for u in cross if u.startswith("score")) == ["score:b/u1", "score:b/u2"]
    # a model's setting changes the model and B's scores, never B's own upstream stores
    refit = _keys(ws.plan(["b"], params={**ON_B, "fit": {"seed": 1}}))
    assert sorted(u for u in cross if cross[u] != refit[u]) == ["fit:a", "score:b/u1", "score:b/u2"]


def test_running_the_test_dataset_after_the_model_fits_nothing_again(tmp_path):
    ws = _workspace(tmp_path)
    assert ws.run(["a"], scheduler="sync").ok
    log = tmp_path / "toy.log"
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("TOY_LOG", str(log))
        assert ws.run(["b"], params=ON_B, scheduler="sync").ok
    assert sorted(toy_log(log)) == ["gen b/u1", "gen b/u2", "score b/u1", "score b/u2"]
    fitted_total = ws.open("fit", "a")["total"][0]
    assert fitted_total == 2 * (1 + 2)  # k = 2 values of n per f-shape
    assert ws.open("score", "b", "u2", params=ON_B)["score"][0] == 2 * 7 * fitted_total


def test_the_readers_upstream_follows_the_models_setting(tmp_path):
    ws = _workspace(tmp_path)
    big = {**ON_B, "fit": {"profile": "big"}}
    plan = ws.plan(["b"], params=big)
    gens = {str(i.unit): i for i in plan if i.unit.stage == "gen"}
    assert gens["gen:b/u1"].params.k == 4 and gens["gen:b/u1"].derived == {"k": "dataset 'a' fit.profile=big"}
    assert gens["gen:a/f1"].params.k == 4 and gens["gen:a/f1"].derived == {"k": "fit.profile=big"}
    with pytest.raises(SetupError, match=r"-p gen.k=3 conflicts with dataset 'a' fit.profile=big, which needs "
                                         r"gen.k=4"):
        ws.plan(["b"], params={**big, "gen": {"k": 3}})


def _profiles_workspace(tmp_path) -> Workspace:
    """a fitted under profile big by its manifest entry; b test-only and e with f-shapes of its own, both at the
    default profile (small)."""
    manifest = tmp_path / "toy.yaml"
    manifest.write_text(json.dumps({"default": "a", "datasets": {
        "a": {"kind": "toy", "shapes": {"f1": 1, "t1": 3}, "params": {"fit": {"profile": "big"}}},
        "b": {"kind": "toy", "shapes": {"u1": 5}},
        "e": {"kind": "toy", "shapes": {"f1": 2, "w1": 4}},
    }}))
    return Workspace(make_pipeline(), [manifest], tmp_path / "cache")


def test_the_readers_upstream_follows_the_profile_the_model_is_fitted_under(tmp_path):
    """b's own fit.profile is small, but the model it reads is a's, fitted under a's big: b's inputs are sized by
    that, at plan time."""
    ws = _profiles_workspace(tmp_path)
    gens = {str(i.unit): i for i in ws.plan(["b"], params=ON_B) if i.unit.stage == "gen"}
    assert gens["gen:b/u1"].params.k == 4 and gens["gen:b/u1"].derived == {"k": "dataset 'a' fit.profile=big"}
    assert gens["gen:a/f1"].params.k == 4
    assert ws.run(["b"], params=ON_B, scheduler="sync").ok


def test_a_model_fitted_under_another_profile_than_the_readers_own_is_refused_at_plan_time(tmp_path):
    """e fits its own model on its f-shapes under small, which fixes e's gen.k at 2; a's model needs 4."""
    ws = _profiles_workspace(tmp_path)
    with pytest.raises(SetupError) as err:
        ws.plan(["e"], params=ON_B)
    assert str(err.value) == ("dataset 'a' fit.profile=big, which needs gen.k=4, conflicts with fit.profile=small, "
                              "which needs gen.k=2")
    assert ws.plan(["e"], params={**ON_B, "fit": {"profile": "big"}})  # one profile for both: no conflict


def test_a_dataset_without_a_model_has_no_readers_and_a_manifest_can_name_one(tmp_path):
    ws = _workspace(tmp_path)
    plain = ws.plan(["b"])
    assert sorted(str(i.unit) for i in plain) == ["gen:b/u1", "gen:b/u2"]
    # c's manifest entry names a's model; so does a -p, which takes precedence
    assert "fit:a" in _keys(ws.plan(["c"])) and "score:c/v1" in _keys(ws.plan(["c"]))
    assert ws.run(["c"], scheduler="sync").ok


def test_a_model_from_an_unknown_dataset_or_one_without_the_stage_is_refused_at_plan_time(tmp_path):
    ws = _workspace(tmp_path)
    with pytest.raises(SetupError, match="nosuch"):
        ws.plan(["b"], params={"score": {"model": "nosuch"}})
    with pytest.raises(SetupError, match=r"score:a/t1 needs fit:c, which dataset 'c' does not have"):
        ws.plan(["a"], params={"score": {"model": "c"}})


def test_a_model_named_by_the_datasets_own_name_is_its_own_model(tmp_path):
    ws = _workspace(tmp_path)
    assert _keys(ws.plan(["a"], params={"score": {"model": "a"}})) == _keys(ws.plan(["a"]))
