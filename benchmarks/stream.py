"""Benchmark: training patches per second from the cached stream vs an on-the-fly reference loader.

Ours: ``stages.training.stream.assemble_batch`` over cached arrays (kNN, eq. 1 draws, PCA frames) of two 100k
clouds, batches of 145 at the paper's 700 / 1200 points. Reference: what SHS-style loaders do per sample — a
kd-tree query of the 700 neighbours (trees prebuilt, as those loaders cache them), eq. 1's weighted draw of 1200
points over the whole cloud with ``rng.choice(p=..., replace=False)``, and an SVD of the patch — on the same clouds
and queries. Both in this process.

    python benchmarks/stream.py

Writes reports/benchmarks/stream.json.
"""
from __future__ import annotations

import os
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from benchmarks._report import write_result  # noqa: E402
from stages.ops.global_sampling import global_sample  # noqa: E402
from stages.ops.knn import KnnIndex  # noqa: E402
from stages.ops.patches import ShapeArrays  # noqa: E402
from stages.ops.pca import pca_frames  # noqa: E402
from stages.synth.generate import generate_cloud  # noqa: E402
from stages.training.stream import EpochSampler, TrainingShape, assemble_batch  # noqa: E402

K, R, BATCH, QUERIES = 700, 1200, 145, 1000


def cached_shape(name: str, seed: int) -> tuple[TrainingShape, np.ndarray, np.ndarray]:
    cloud = generate_cloud("torus", name, n=100_000, seed=seed)
    points, normals = cloud["points"], cloud["normals"]
    ids = np.sort(np.random.default_rng(seed).choice(len(points), QUERIES, replace=False)).astype(np.int32)
    found = KnnIndex(points).query(ids, K)
    radius = found.dist[:, -1]
    sample = global_sample(points, ids, R, seed=seed)
    arrays = ShapeArrays(points, normals, ids, found.idx, radius, pca_frames(points, found.idx, radius),
                         sample.idx, sample.dmax)
    return TrainingShape(arrays, np.ones(QUERIES, np.float32)), points, ids


def reference_sample(tree, points: np.ndarray, query: int, rng: np.random.Generator) -> np.ndarray:
    """One patch and global sample the on-the-fly way; returns the rotated patch (K, 3)."""
    dist, idx = tree.query(points[query], k=K)
    patch = (points[idx] - points[query]) / dist[-1]
    d = np.linalg.norm(points - points[query], axis=1)
    g = np.clip(1 - 1.5 * d / d.max(), 0.05, 1)
    g[rng.choice(len(points), int(R / 1.5), replace=False)] = 1.0
    chosen = rng.choice(len(points), R, replace=False, p=g / g.sum())
    centred = patch - patch.mean(axis=0)
    u = np.linalg.svd(centred.T, full_matrices=False)[0]
    _ = (points[chosen] - points[query]) / d.max() @ u
    return patch @ u


def main() -> None:
    from scipy.spatial import cKDTree

    shapes, clouds = [], []
    for i, name in enumerate(("torus100k", "torus100k_noise_white_5.00e-02")):
        shape, points, ids = cached_shape(name, i)
        shapes.append(shape)
        clouds.append((cKDTree(points), points, ids))
    sampler = EpochSampler([QUERIES, QUERIES], [1, 1], 20 * BATCH, BATCH, seed=0)
    plan = sampler.epoch()
    start = time.perf_counter()
    for batch in plan:
        assemble_batch(shapes, *batch, m=43)
    ours = len(plan) * BATCH / (time.perf_counter() - start)
    rng = np.random.default_rng(0)
    count = 60
    start = time.perf_counter()
    for i in range(count):
        tree, points, ids = clouds[i % 2]
        reference_sample(tree, points, int(ids[i]), rng)
    reference = count / (time.perf_counter() - start)
    write_result("stream", {"command": "python benchmarks/stream.py", "cores": os.cpu_count(), "k": K, "r": R,
                            "batch": BATCH, "ours_patches_per_s": round(ours, 1),
                            "reference_patches_per_s": round(reference, 2), "speedup": round(ours / reference, 1),
                            "target": ">= 50x"})


if __name__ == "__main__":
    main()
