"""The benchmarks' test data: a generated torus as the stages cache it, without a cache."""
from __future__ import annotations

import time

import numpy as np

from stages import pretrained
from stages.formats.model_file import ModelFile, load_model_file
from stages.ops.global_sampling import global_sample
from stages.ops.knn import KnnIndex
from stages.ops.patches import Batch, PatchSource, ShapeArrays
from stages.ops.pca import pca_frames
from stages.synth.generate import generate_cloud


def cached_arrays(name: str, *, queries: int, k: int, r_prime: int, r: int | None = None, n: int = 100_000,
                  seed: int = 0) -> tuple[ShapeArrays, float]:
    """The torus variant ``name`` (e.g. "torus100k_noise_white_5.00e-02") of n points with ``queries`` random
    query rows (sorted ids, drawn with ``seed``): their k nearest neighbours, one eq. 1 draw of r' points (its first
    r kept, all when r is None) and PCA frames. Returns the arrays and the global sampling's seconds."""
    cloud = generate_cloud("torus", name, n=n, seed=seed, pidx_count=min(5000, n))
    points = cloud["points"]
    ids = np.sort(np.random.default_rng(seed).choice(n, queries, replace=False)).astype(np.int32)
    found = KnnIndex(points).query(ids, k)
    radius = found.dist[:, -1]
    start = time.perf_counter()
    sample = global_sample(points, ids, r_prime, seed=seed)
    seconds = time.perf_counter() - start
    draws = sample.idx if r is None else np.ascontiguousarray(sample.idx[:, :, :r])
    arrays = ShapeArrays(points, cloud["normals"], ids, found.idx, radius, pca_frames(points, found.idx, radius),
                         draws, sample.dmax)
    return arrays, seconds


def shipped_model_batches(name: str, queries: int) -> tuple[ModelFile, ShapeArrays, list[Batch]]:
    """The shipped default model file, the torus variant ``name``'s arrays at its K, R and r' for ``queries`` query
    rows (``cached_arrays``), and their patch batches of ``predict_normals``' size, draw 0, in query order."""
    from stages.training.inference import BATCH

    model_file = load_model_file(pretrained.card(pretrained.DEFAULT).verified_file())
    network = model_file.network
    arrays, _ = cached_arrays(name, queries=queries, k=network["patch_points"], r_prime=model_file.r_prime,
                              r=network["global_points"])
    source = PatchSource([arrays])
    batches = []
    for start in range(0, queries, BATCH):
        rows = np.arange(start, min(start + BATCH, queries))
        batches.append(source.batch(np.zeros_like(rows), rows, np.zeros_like(rows), 1))
    return model_file, arrays, batches
