"""``neural_field``: NeuralGF's field per test cloud, keyed by the cloud and the field's settings alone, with units
only where an ``orient`` with ``neural_gf`` reads it. An MST-only orient keys as an orient without the field's stage
(its settings as orient's own params), so MST stores made that way are reused; with ``neural_gf`` the oriented rows
are bit for bit those of fitting the field inside orient (the reference ``_orient_as_before``); another model reuses
every field.

The fits use a small field (``NeuralGFConfig.cpu`` patched for the test, sync scheduler): the stage's key names the
profile, not its settings, so these stores live in the test's own cache only."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from pydantic import Field

from pipeline.api import Workspace
from stages.app import PIPELINE
from stages.dag import orient
from stages.normal_rows import KIND, matches, rows_of
from stages.ops.orient_mst import sign_correct
from tests.tiny import tiny_workspace

PARAMS = {"knn": {"k": 128}, "global_sampling": {"r": 128}, "queries": {"pool": 100}, "baseline": {"pca_k": [18, 112]},
          "pca_frames": {"k": 128}, "train": {"epochs": 1}}
NGF = {**PARAMS, "orient": {"methods": ["mst", "neural_gf"]}}
FIELDS = "points: 2000\npidx: 80\ntrain: [torus]\ntest: [d20]\nanalytic: []\ntrain_noise: [0.0]"


def _small_field():
    from stages.training.neural_field import NeuralGFConfig

    return NeuralGFConfig(hidden_layers=2, hidden_width=32, iterations=30, warmup_iterations=10, lr=5e-3,
                          queries_per_iteration=500, raw_per_iteration=250, copies=2, threads=1)


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    from stages.training.neural_field import NeuralGFConfig

    patch = pytest.MonkeyPatch()
    patch.setattr(NeuralGFConfig, "cpu", classmethod(lambda cls: _small_field()))
    try:
        ws, _ = tiny_workspace(tmp_path_factory.mktemp("field"), FIELDS, NGF, only=("orient",))
        yield ws
    finally:
        patch.undo()


def _tests(ws: Workspace) -> list[str]:
    return [u.member for u in ws.units("orient", "tiny")]


def _with_orient(ws: Workspace, stage) -> Workspace:
    stages = tuple(stage if s.name == "orient" else s for s in PIPELINE.stages if s.name != "neural_field")
    return Workspace(dataclasses.replace(PIPELINE, stages=stages), ws.manifest_paths, ws.cache.root)


class _ParamsBefore(orient.OrientParams):
    """orient's params up to the field's own stage."""

    neural_gf_profile: str = "cpu"
    seed: int = Field(2023, ge=0)


def test_an_mst_only_orient_keys_as_before_and_asks_for_no_field(tiny):
    """Against a plan of a pipeline whose orient takes the field's settings as its own params, with no neural_field
    Dep or stage (and no key_extra: MST uses no torch)."""
    before = _with_orient(tiny, dataclasses.replace(orient.STAGE, params=_ParamsBefore, retired_params={},
                                                    deps=(orient.STAGE.deps[0],)))
    for params in (PARAMS, {**PARAMS, "orient": {"mst_graph": "evaluation", "mst_k": 8}},
                   {**PARAMS, "train": {"epochs": 2}}):
        now = tiny.plan(["tiny"], params=params)
        assert not [i for i in now if i.unit.stage == "neural_field"]
        assert {str(i.unit): i.key for i in now} == {str(i.unit): i.key for i in before.plan(["tiny"], params=params)}
        assert all("neural_field" not in i.provenance["deps"] for i in now if i.unit.stage == "orient")


def _orient_as_before(ws: Workspace, shape: str, params) -> np.ndarray:
    """The reference compute of the neural_gf rows: the field fitted inside the orient unit (cpu profile, one
    thread, seed 2023) and its outward normals at the evaluation points giving the sign."""
    from stages.training.neural_field import NeuralGFConfig, fit_neural_gf, outward_normals

    source = ws.open("source", "tiny", shape)
    points = source["points"][source["pidx"]]
    config = dataclasses.replace(NeuralGFConfig.cpu(), threads=1)
    field = outward_normals(fit_neural_gf(source["points"], config, seed=2023), points)
    sources = orient.OrientParams().sources
    rows = [n for stage in PIPELINE.providers(KIND, "orient") if stage != "orient"
            for store in [ws.open_many(stage, "tiny", params=params).get(shape)] if store is not None
            for row, n in zip(rows_of(store), store["normals"]) if any(matches(row, s) for s in sources)]
    return np.stack([sign_correct(n, field) for n in rows])


def test_neural_gf_rows_are_bit_identical_to_fitting_inside_orient(tiny, monkeypatch):
    from stages.training.neural_field import NeuralGFConfig

    monkeypatch.setattr(NeuralGFConfig, "cpu", classmethod(lambda cls: _small_field()))
    for shape in _tests(tiny)[:2]:
        store = tiny.open("orient", "tiny", shape, params=NGF)
        ngf = [m for m, label in enumerate(store.attrs["methods"]) if label.endswith(" + NGF-sign")]
        assert len(ngf) == 2  # PCA (k=112) and the network
        np.testing.assert_array_equal(store["normals"][ngf], _orient_as_before(tiny, shape, PARAMS))
        field = tiny.open("neural_field", "tiny", shape, params=NGF)
        assert field["normals"].shape == (80, 3) and field.attrs["iterations"] == 30


def test_another_model_reuses_every_field_and_reorients(tiny):
    plan = tiny.plan(["tiny"], params=NGF)
    fields = {str(i.unit): i.key for i in plan if i.unit.stage == "neural_field"}
    assert sorted(fields) == sorted(f"neural_field:tiny/{s}" for s in _tests(tiny))
    for train in ({"epochs": 1, "seed": 2}, {"epochs": 2}):
        other = tiny.plan(["tiny"], params={**NGF, "train": train})
        assert {str(i.unit): (i.key, i.action) for i in other if i.unit.stage == "neural_field"} == {
            unit: (key, "reuse") for unit, key in fields.items()}
        assert {i.action for i in other if i.unit.stage in ("train", "orient")} == {"run"}
    # the field's own settings do make new fields, and orient follows them
    seeded = tiny.plan(["tiny"], params={**NGF, "neural_field": {"seed": 7}})
    assert {i.action for i in seeded if i.unit.stage in ("neural_field", "orient")} == {"run"}
    assert {i.action for i in seeded if i.unit.stage == "train"} == {"reuse"}


def test_the_field_store_is_deterministic_and_holds_only_its_declared_array(tiny, tmp_path, monkeypatch):
    from stages.training.neural_field import NeuralGFConfig

    monkeypatch.setattr(NeuralGFConfig, "cpu", classmethod(lambda cls: _small_field()))
    again = Workspace(PIPELINE, tiny.manifest_paths, tmp_path / "again")
    assert again.run(["tiny"], params=NGF, only=["neural_field"], scheduler="sync").ok
    for shape in _tests(tiny):
        store = tiny.open("neural_field", "tiny", shape, params=NGF)
        assert sorted(store.arrays) == ["normals"]
        assert again.open("neural_field", "tiny", shape, params=NGF).arrays == store.arrays
        assert store.attrs["loss_last"] < store.attrs["loss_first"]
