"""Every stage on a tiny generated dataset: exactly the declared arrays, deterministic checksums, and the
properties each stage promises (query first, frames orthonormal, clean shapes fully confident, cheap sigma)."""
import numpy as np
import pytest

from pipeline.api import Workspace
from stages.app import PIPELINE, SHIPPED_MANIFEST
from stages.ops.global_sampling import global_sample, random_set
from tests.tiny import tiny_workspace

PARAMS = {"knn": {"k": 128}, "global_sampling": {"r": 128}, "queries": {"pool": 300},
          "baseline": {"pca_k": [8, 32], "jet_k": 32}, "train": {"epochs": 1}}


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    root = tmp_path_factory.mktemp("tiny")
    ws, manifest = tiny_workspace(root, "points: 1500\npidx: 60\ntrain: [torus]\ntest: [d20]\nanalytic: []\n"
                                  "train_noise: [0.0, 0.05]", PARAMS)
    return ws, manifest, root


@pytest.mark.parametrize("stage", [s.name for s in PIPELINE.stages])
def test_each_stage_writes_exactly_its_declared_arrays_deterministically(tiny, tmp_path, stage):
    ws, manifest, _ = tiny
    again = Workspace(PIPELINE, [SHIPPED_MANIFEST, manifest], tmp_path / "again")
    assert again.run(datasets=["tiny"], params=PARAMS, only=[stage], scheduler="sync").ok
    declared = PIPELINE.stage(stage)
    units = [i for i in ws.plan(["tiny"], params=PARAMS) if i.unit.stage == stage]
    if stage == "imported":
        assert units == []
        pytest.skip("imported has units only where a dataset names imported methods (test_evaluation_stages.py)")
    if stage == "neural_field":
        assert units == []
        pytest.skip("neural_field has units only where orient's methods hold neural_gf (test_neural_field_stage.py)")
    if stage == "pretrained":
        assert units == []
        pytest.skip("pretrained has units only where pretrained.model names a shipped model (test_pretrained.py)")
    if stage in ("denoise", "denoise_tables"):
        assert units == []
        pytest.skip(f"{stage} has units only where denoise_tables.columns names columns (test_denoise_stage.py)")
    assert units
    for item in units:
        store = ws.open(stage, "tiny", item.unit.member, params=PARAMS)
        assert sorted(store.arrays) == sorted(o.name for o in declared.outputs)
        for out in declared.outputs:
            assert np.dtype(store.arrays[out.name]["dtype"]) == np.dtype(out.dtype)
            assert len(store.arrays[out.name]["shape"]) == len(out.shape)
        assert again.open(stage, "tiny", item.unit.member, params=PARAMS).arrays == store.arrays


def test_queries_are_pidx_for_test_shapes_and_a_pool_for_training_shapes(tiny):
    ws = tiny[0]
    test = ws.open("queries", "tiny", "d201500", params=PARAMS)
    assert np.array_equal(test["ids"], ws.open("source", "tiny", "d201500")["pidx"])
    train = ws.open("queries", "tiny", "torus1500", params=PARAMS)["ids"]
    assert train.shape == (300,) and len(np.unique(train)) == 300 and (np.diff(train) > 0).all()


def test_knn_rows_start_with_the_query_and_are_sorted(tiny):
    ws = tiny[0]
    points = ws.open("source", "tiny", "torus1500")["points"].astype(np.float64)
    ids = ws.open("queries", "tiny", "torus1500", params=PARAMS)["ids"]
    knn = ws.open("knn", "tiny", "torus1500", params=PARAMS)
    idx = knn["idx"]
    assert idx.shape == (300, 128) and np.array_equal(idx[:, 0], ids)
    dist = np.linalg.norm(points[idx] - points[ids][:, None], axis=2)
    assert (np.diff(dist, axis=1) >= -1e-6).all()
    assert np.allclose(knn["kth"], dist[:, -1], atol=1e-5)
    brute = np.sort(np.linalg.norm(points[None] - points[ids][:, None], axis=2), axis=1)[:, :128]
    assert np.allclose(np.sort(dist, axis=1), brute, atol=1e-5)


def test_frames_are_orthonormal_and_global_samples_hold_the_query(tiny):
    ws = tiny[0]
    frames = ws.open("pca_frames", "tiny", "d201500", params=PARAMS)["frames"].astype(np.float64)
    assert np.allclose(frames.transpose(0, 2, 1) @ frames, np.eye(3), atol=1e-5)
    sample = ws.open("global_sampling", "tiny", "d201500", params=PARAMS)
    ids = ws.open("queries", "tiny", "d201500", params=PARAMS)["ids"]
    idx = sample["idx"]
    assert idx.shape == (1, 60, 128) and (idx[0] == ids[:, None]).any(axis=1).all()
    assert all(len(set(row.tolist())) == 128 for row in idx[0])
    # U (the uniform set) is not stored: the stored seed rebuilds it, and with it the stored row itself
    points = ws.open("source", "tiny", "d201500", params=PARAMS)["points"]
    again = global_sample(points, ids[:3], 128, seed=sample.attrs["seed"])
    np.testing.assert_array_equal(again.idx[0], idx[0, :3])
    for row, query in enumerate(ids[:3]):
        np.testing.assert_array_equal(random_set(sample.attrs["seed"], 0, int(query), len(points), 128),
                                      again.r_set[0, row])


def test_a_clean_shape_is_fully_confident_and_noise_lowers_confidence(tiny):
    ws = tiny[0]
    clean = ws.open("confidence", "tiny", "torus1500", params=PARAMS)
    assert np.array_equal(clean["c_s"], np.ones(1500, np.float32)) and (clean["c_n"] == 1).all()
    noisy = ws.open("confidence", "tiny", "torus1500_noise_white_5.00e-02", params=PARAMS)
    assert noisy["c_s"].mean() < 0.99 and noisy["c_n"].mean() < 1
    match = ws.open("twin_match", "tiny", "torus1500_noise_white_5.00e-02", params=PARAMS)
    expected = np.exp(-match["d_s"].astype(np.float64) / (match.attrs["scale_diag"] * 0.05))
    assert np.allclose(noisy["c_s"], expected, rtol=1e-6)


def test_a_sigma_change_recomputes_only_confidence_and_its_dependents(tiny):
    ws = tiny[0]
    plan = ws.plan(["tiny"], params={**PARAMS, "confidence": {"sigma_n": 0.03}})
    rerun = {i.unit.stage for i in plan if i.action == "run"}
    # the kd-tree matching stays cached
    assert rerun == {"confidence", "train", "predict", "orient", "evaluate", "tables"}
    reasons = {i.unit.stage: i.reasons[0] for i in plan if i.action == "run"}
    assert reasons["confidence"].kind == "params" and "confidence.sigma_n 0.06→0.03" in reasons["confidence"].detail
    assert reasons["train"].kind == "upstream" and "confidence.sigma_n" in reasons["train"].detail


def test_only_training_shapes_get_confidences(tiny):
    ws = tiny[0]
    shapes = {i.unit.member for i in ws.plan(["tiny"], params=PARAMS) if i.unit.stage == "confidence"}
    assert shapes == {"torus1500", "torus1500_noise_white_5.00e-02"}
