"""Patches that reach past their K nearest (``train.reach``): the stage inputs and a user's scan take the same ranks of
the same neighbours, with the radius and the PCA frame of the points the network sees."""
from types import SimpleNamespace

import numpy as np
import pytest

from stages.dag.train import load_training_shape
from stages.model.config import NetworkConfig
from stages.ops.patches import patch_ranks
from stages.ops.pca import patch_radius, pca_frames
from stages.training.shape_inputs import shape_arrays


def _stores(points: np.ndarray, ids: np.ndarray, k: int) -> dict:
    order = np.argsort(np.linalg.norm(points[None] - points[ids][:, None], axis=2), axis=1, kind="stable")
    rng = np.random.default_rng(1)
    return {"source": {"points": points, "normals": np.tile(np.float32([0, 0, 1]), (len(points), 1))},
            "knn": {"idx": order[:, :k].astype(np.int32)}, "queries": {"ids": ids},
            "global_sampling": {"idx": rng.integers(0, len(points), (1, len(ids), 8)).astype(np.int32),
                                "dmax": np.ones(len(ids), np.float32)}}


def test_a_reaching_patch_takes_its_ranks_with_their_radius_and_frame():
    points = np.random.default_rng(0).normal(size=(300, 3)).astype(np.float32)
    ids = np.arange(0, 300, 30)
    stores = _stores(points, ids, 64)
    arrays = shape_arrays(stores.__getitem__, 16, 8, reach=4)
    expected = stores["knn"]["idx"][:, patch_ranks(16, 4)]
    radius = np.linalg.norm(points[expected[:, -1]] - points[ids], axis=1)
    assert np.array_equal(arrays.knn, expected) and expected[:, -1].tolist() == stores["knn"]["idx"][:, 63].tolist()
    assert np.allclose(arrays.kth, radius, rtol=1e-6)
    assert np.array_equal(arrays.frames, pca_frames(points, expected, arrays.kth))


def test_a_reaching_patch_framed_by_its_nearest_keeps_their_radius_and_frame():
    points = np.random.default_rng(3).normal(size=(300, 3)).astype(np.float32)
    ids = np.arange(0, 300, 30)
    stores = _stores(points, ids, 64)
    nearest = stores["knn"]["idx"][:, :16]
    computed = shape_arrays(stores.__getitem__, 16, 8, reach=4, scale="nearest", frames="computed")
    radius = np.linalg.norm(points[nearest[:, -1]] - points[ids], axis=1)
    assert np.array_equal(computed.knn, stores["knn"]["idx"][:, patch_ranks(16, 4)])
    assert np.allclose(computed.kth, radius, rtol=1e-6)
    assert np.array_equal(computed.frames, pca_frames(points, nearest, computed.kth))
    cached = {"radius": np.full(len(ids), 0.5, np.float32), "frames": np.tile(np.eye(3, dtype=np.float32), (10, 1, 1))}
    arrays = shape_arrays({**stores, "pca_frames": cached}.__getitem__, 16, 8, reach=4, scale="nearest")
    assert np.array_equal(arrays.kth, cached["radius"]) and np.array_equal(arrays.frames, cached["frames"])


def test_a_wider_frame_is_fitted_to_its_nearest_while_the_patch_keeps_its_radius():
    points = np.random.default_rng(4).normal(size=(300, 3)).astype(np.float32)
    ids = np.arange(0, 300, 30)
    stores = _stores(points, ids, 64)
    wide = stores["knn"]["idx"][:, :48]
    arrays = shape_arrays(stores.__getitem__, 16, 8, frames="computed", frame_k=48)
    assert np.array_equal(arrays.knn, stores["knn"]["idx"][:, :16])
    assert np.allclose(arrays.kth, np.linalg.norm(points[arrays.knn[:, -1]] - points[ids], axis=1), rtol=1e-6)
    fitted = np.linalg.norm(points[wide[:, -1]] - points[ids], axis=1).astype(np.float32)
    assert np.allclose(arrays.frames, pca_frames(points, np.ascontiguousarray(wide), fitted), atol=1e-6)
    cached = {"radius": np.full(len(ids), 9.0, np.float32), "frames": np.tile(np.eye(3, dtype=np.float32), (10, 1, 1))}
    from_store = shape_arrays({**stores, "pca_frames": cached}.__getitem__, 16, 8, frame_k=48)
    assert np.array_equal(from_store.frames, cached["frames"]) and np.allclose(from_store.kth, arrays.kth)


def test_a_knn_store_narrower_than_the_reach_is_refused_naming_the_fix():
    points = np.random.default_rng(0).normal(size=(100, 3)).astype(np.float32)
    stores = _stores(points, np.arange(5), 32)
    with pytest.raises(ValueError, match=r"the patches read 64 neighbours, but the knn store holds 32: give "
                                         r"-p knn.k=64 or more"):
        shape_arrays(stores.__getitem__, 16, 8, reach=4)


def test_a_scan_gets_the_patches_the_stages_build(monkeypatch):
    """``cloud_normals`` (``normals estimate``) queries reach x K neighbours and keeps the same ranks."""
    from stages.training import inference

    points = np.random.default_rng(2).normal(size=(400, 3)).astype(np.float32)
    seen = []
    monkeypatch.setattr(inference, "network_from_parts", lambda *a: None)
    monkeypatch.setattr(inference, "predict_normals",
                        lambda model, arrays, branch: seen.append(arrays) or np.zeros((len(arrays.ids), 3), np.float32))

    class File:
        network = {"patch_points": 16, "global_points": 8, "patch_reach": 3, "global_branch": True}
        weights, layout, r_prime = None, None, 32

    inference.cloud_normals(points, File(), workers=1)
    File.network = {**File.network, "patch_frame": "nearest"}
    inference.cloud_normals(points, File(), workers=1)
    spread, nearest = seen[0], seen[-1]
    order = np.argsort(np.linalg.norm(points[None] - points[spread.ids][:, None], axis=2), axis=1, kind="stable")
    assert np.array_equal(spread.knn, order[:, patch_ranks(16, 3)]) and np.array_equal(nearest.knn, spread.knn)
    distance = np.linalg.norm(points[order] - points[spread.ids][:, None], axis=2)
    assert np.allclose(spread.kth, distance[:, 47], rtol=1e-5) and np.allclose(nearest.kth, distance[:, 15], rtol=1e-5)
    assert np.allclose(nearest.frames, pca_frames(points, order[:, :16].astype(np.int32), nearest.kth), atol=1e-5)


@pytest.mark.parametrize(("rule", "band_k", "width"), [("residual", None, 4.0), ("band", None, 4.0), ("band", 8, 6.0)])
def test_a_computed_frame_rule_frames_each_patch_as_its_op_does_in_the_stages_and_a_scan(monkeypatch, rule, band_k,
                                                                                          width):
    """``frame_rule="residual"`` / ``"band"``: the stage inputs (cached frames or not), the train stage's loader of a
    network with that setting and ``cloud_normals`` take, per patch, the frame ``residual_frames`` chooses between
    its K nearest and its frame_k nearest, or ``band_frames`` fits to those of its frame_k nearest within ``width``
    deviations of the plane of the K (or ``band_k``) nearest."""
    from stages.ops.pca import band_frames, residual_frames
    from stages.training import inference

    def ruled(points, knn):
        if rule == "residual":
            return residual_frames(points, knn[:, :16], knn[:, :64])[0]
        return band_frames(points, np.ascontiguousarray(knn[:, :64]), band_k or 16, width=width)[0]

    rng = np.random.default_rng(5)
    xy = rng.uniform(-1, 1, (400, 2))
    points = np.column_stack([xy, 0.5 * (xy ** 2).sum(axis=1) + rng.normal(0, 0.02, 400) * (xy[:, 0] > 0)])
    points = points.astype(np.float32)
    ids = np.arange(0, 400, 4)
    stores = _stores(points, ids, 64)
    expected = ruled(points, stores["knn"]["idx"])
    _, took_wide = residual_frames(points, stores["knn"]["idx"][:, :16], stores["knn"]["idx"][:, :64])
    assert 0 < took_wide.mean() < 1
    wide = pca_frames(points, stores["knn"]["idx"][:, :64], patch_radius(points, stores["knn"]["idx"][:, :64]))
    assert not np.allclose(expected, wide, atol=1e-3)  # the rule's frames are not every patch's wide frame
    cached = {"radius": np.full(len(ids), 9.0, np.float32), "frames": np.tile(np.eye(3, dtype=np.float32), (100, 1, 1))}
    for frames in ("cached", "computed"):
        arrays = shape_arrays({**stores, "pca_frames": cached}.__getitem__, 16, 8, frames=frames, frame_k=64,
                              frame_rule=rule, band_k=band_k, band_width=width)
        assert np.array_equal(arrays.frames, expected)
        assert np.allclose(arrays.kth, np.linalg.norm(points[arrays.knn[:, -1]] - points[ids], axis=1), rtol=1e-6)
    network = NetworkConfig.tiny(patch_points=16, global_points=8, frame_points=64, frame_rule=rule,
                                 band_points=band_k, band_width=width)
    context = SimpleNamespace(load=lambda stage, shape: {**stores, "pca_frames": cached}[stage])
    trained = load_training_shape(context, "shape", SimpleNamespace(network=network),
                                  SimpleNamespace(target="gt", weighting="none"))
    assert np.array_equal(trained.arrays.frames, expected)
    seen = []
    monkeypatch.setattr(inference, "network_from_parts", lambda *a: None)
    monkeypatch.setattr(inference, "predict_normals",
                        lambda model, arrays, branch: seen.append(arrays) or np.zeros((len(arrays.ids), 3), np.float32))

    class File:
        network = {"patch_points": 16, "global_points": 8, "frame_points": 64, "frame_rule": rule,
                   "global_branch": True, **({} if band_k is None else {"band_points": band_k, "band_width": width})}
        weights, layout, r_prime = None, None, 32

    inference.cloud_normals(points, File(), workers=1)
    (scan,) = seen
    order = np.argsort(np.linalg.norm(points[None] - points[scan.ids][:, None], axis=2), axis=1, kind="stable")
    assert np.allclose(scan.frames, ruled(points, order[:, :64].astype(np.int32)), atol=1e-5)
