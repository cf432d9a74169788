"""Batch assembly against a per-sample loop (bit for bit against an exactly rounded emulation of the float32
arithmetic the module docstring promises, and within float64 rounding of the exact values), and the frame round
trip."""
import numpy as np
import pytest

from stages.ops.patches import ShapeArrays, assemble
from stages.ops.pca import normalise_patch, pca_frames


def _shape(n=400, q=30, k=16, d=2, r=50, seed=0):
    rng = np.random.default_rng(seed)
    points = rng.normal(size=(n, 3)).astype(np.float32)
    normals = rng.normal(size=(n, 3)).astype(np.float32)
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    ids = rng.choice(n, q, replace=False).astype(np.int32)
    dist = np.linalg.norm(points[ids][:, None] - points[None], axis=2)
    knn = np.argsort(dist, axis=1)[:, :k].astype(np.int32)
    kth = np.take_along_axis(dist, knn[:, -1:], axis=1)[:, 0].astype(np.float32)
    frames = pca_frames(points, knn, kth)
    global_idx = np.stack([np.stack([rng.choice(n, r, replace=False) for _ in range(q)]) for _ in range(d)])
    global_idx = global_idx.astype(np.int32)
    global_idx[1, 0, -5:] = -1
    return ShapeArrays(points, normals, ids, knn, kth, frames, global_idx, dist.max(axis=1).astype(np.float32))


def _fma(a, b, c):
    """float32 fma(a, b, c), exactly rounded: a*b + c in float64 (a*b is exact there), made round-to-odd from its
    TwoSum error, then rounded once more to float32 (exact, as 53 >= 2 * 24 + 2)."""
    a, b, c = np.broadcast_arrays(*(np.asarray(v, np.float32).astype(np.float64) for v in (a, b, c)))
    product = a * b
    total = product + c
    back = total - product
    error = (product - (total - back)) + (c - back)
    bits = total.view(np.int64).copy()
    inexact = (error != 0) & (bits % 2 == 0)
    bits[inexact] += np.where((error[inexact] > 0) == (total[inexact] > 0), 1, -1)
    return bits.view(np.float64).astype(np.float32)


def _turned(rows, frame, fused):
    """rows (L, 3) f32 @ frame (3, 3) f32 entry by entry: sgemm's fma chain from +0, or einsum's sums from +0."""
    out = np.zeros((len(rows), 3), np.float32)
    for k in range(3):
        for j in range(3):
            if fused:
                out[:, k] = _fma(rows[:, j], frame[j, k], out[:, k])
            else:
                out[:, k] = out[:, k] + rows[:, j] * frame[j, k]
    return out


def test_assemble_is_bit_exact_float32_arithmetic():
    import torch

    # torch's kernels without FMA (ATEN_CPU_CAPABILITY=default) round each fused product twice: within an ulp then
    fused_kernels = torch.backends.cpu.get_cpu_capability() != "DEFAULT"
    s = _shape()
    rows, draws = np.array([0, 3, 3, 29, 0]), np.array([1, 0, 1, 1, 0])
    for m in (1, 5):
        batch = assemble(s, rows, draws, m=m)
        for b, (q, d) in enumerate(zip(rows, draws)):
            u, p = s.frames[q], s.points[s.ids[q]]
            g = s.global_idx[d, q]
            sample = np.where((g >= 0)[:, None], (s.points[g] - p) / s.dmax[q], np.float32(0))
            expected = {"patch": _turned((s.points[s.knn[q]] - p) / s.kth[q], u, True),
                        "global_sample": _turned(sample, u, True),
                        "normal": _turned(s.normals[s.ids[q]][None], u, False)[0],
                        "neighbour_normals": _turned(s.normals[s.knn[q, :m]], u, m > 1), "frames": u}
            for name, value in expected.items():
                got = getattr(batch, name)[b]
                assert value.dtype == np.float32 and got.dtype == np.float32
                if fused_kernels:
                    assert got.tobytes() == value.tobytes(), (name, b, m)
                else:
                    np.testing.assert_allclose(got, value, rtol=0, atol=2.5e-7)
    assert not np.signbit(batch.patch[:, 0]).any() and not np.signbit(batch.global_sample[0, -5:]).any()


def test_assemble_matches_a_per_sample_loop():
    s = _shape()
    rows, draws = np.array([0, 3, 3, 29]), np.array([1, 0, 1, 1])
    batch = assemble(s, rows, draws, m=5)
    for b, (q, d) in enumerate(zip(rows, draws)):
        u = s.frames[q].astype(np.float64)
        p = s.points[s.ids[q]].astype(np.float64)
        patch = (s.points[s.knn[q]] - p) / s.kth[q] @ u
        assert np.allclose(batch.patch[b], patch, atol=1e-5)
        g = s.global_idx[d, q]
        expected = np.where((g >= 0)[:, None], (s.points[g] - p) / s.dmax[q] @ u, 0.0)
        assert np.allclose(batch.global_sample[b], expected, atol=1e-5)
        assert np.allclose(batch.normal[b], s.normals[s.ids[q]] @ u, atol=1e-6)
        assert np.allclose(batch.neighbour_normals[b], s.normals[s.knn[q, :5]] @ u, atol=1e-6)
    assert np.allclose(batch.patch[:, 0], 0) and np.abs(batch.patch).max() <= 1 + 1e-5
    assert (batch.global_sample[0, -5:] == 0).all()
    assert np.allclose(batch.patch, normalise_patch(s.points, s.knn, s.kth, s.frames)[rows], atol=1e-5)


def test_frames_round_trip_the_target_to_the_world():
    s = _shape(seed=1)
    rows = np.arange(30)
    batch = assemble(s, rows, np.zeros(30, int), m=1)
    world = np.einsum("bk,bjk->bj", batch.normal, batch.frames)
    assert np.allclose(world, s.normals[s.ids], atol=1e-5)


@pytest.mark.parametrize("kwargs,message", [
    ({"rows": np.array([30]), "draws": np.array([0])}, r"rows must be in \[0, Q=30\)"),
    ({"rows": np.array([0]), "draws": np.array([2])}, r"draws must be in \[0, D=2\)"),
    ({"rows": np.array([0, 1]), "draws": np.array([0])}, "equal-length"),
])
def test_bad_indices_are_refused(kwargs, message):
    with pytest.raises(ValueError, match=message):
        assemble(_shape(), m=3, **kwargs)


def test_inconsistent_arrays_are_refused():
    s = _shape()
    with pytest.raises(ValueError, match=r"frames must have shape \(30, 3, 3\)"):
        ShapeArrays(s.points, s.normals, s.ids, s.knn, s.kth, s.frames[:3], s.global_idx, s.dmax)


@pytest.mark.parametrize("k", [2, 3, 16, 128, 129])
def test_a_patch_of_reach_one_is_the_k_nearest(k):
    from stages.ops.patches import patch_ranks

    assert np.array_equal(patch_ranks(k, 1), np.arange(k))


@pytest.mark.parametrize(("k", "reach"), [(16, 2), (128, 4), (129, 3), (128, 8)])
def test_a_reaching_patch_keeps_the_nearest_half_whole_and_ends_at_its_reach(k, reach):
    from stages.ops.patches import patch_ranks

    ranks = patch_ranks(k, reach)
    near = k - k // 2
    assert len(ranks) == k and np.all(np.diff(ranks) > 0)  # K distinct ranks, sorted by distance
    assert np.array_equal(ranks[:near], np.arange(near)) and ranks[-1] == reach * k - 1
    gaps = np.diff(ranks[near:])
    assert gaps.max() - gaps.min() <= 1  # the far half evenly spaced (rounded)


def test_a_patch_rank_count_or_reach_out_of_range_is_refused():
    from stages.ops.patches import patch_ranks

    with pytest.raises(ValueError, match="reach"):
        patch_ranks(16, 0)
    with pytest.raises(ValueError, match="k"):
        patch_ranks(1, 2)
