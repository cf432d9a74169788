"""Tiny data for tests and benchmarks: a generated dataset on top of the shipped manifest (the stage tests' module
fixtures) and a synthetic training shape (the trainer's)."""
from pathlib import Path
from typing import Any

from pipeline.api import Workspace
from stages.app import PIPELINE, SHIPPED_MANIFEST


def tiny_workspace(root: Path, fields: str, params: dict[str, dict[str, Any]],
                   only: tuple[str, ...] = ()) -> tuple[Workspace, Path]:
    """The workspace of dataset ``tiny`` (kind generated; ``fields``: the rest of its YAML entry, one field per
    line) with a cache under ``root``, after a sync run of ``only`` (every stage when empty) under ``params``."""
    manifest = root / "tiny.yaml"
    indented = "".join(f"    {line}\n" for line in fields.strip().splitlines())
    manifest.write_text("datasets:\n  tiny:\n    kind: generated\n" + indented)
    ws = Workspace(PIPELINE, [SHIPPED_MANIFEST, manifest], root / "cache")
    assert ws.run(datasets=["tiny"], params=params, only=list(only), scheduler="sync").ok
    return ws, manifest


def noisy_sphere_training_shape(n: int, k: int, r: int, q: int = 8, seed: int = 0):
    """A noisy sphere of n points as a training shape: q queries, their k nearest neighbours, one global draw of r
    points, random confidence weights (q,)."""
    import numpy as np

    from stages.ops.patches import ShapeArrays
    from stages.ops.pca import pca_frames
    from stages.training.stream import TrainingShape

    rng = np.random.default_rng(seed)
    points = rng.normal(size=(n, 3))
    points /= np.linalg.norm(points, axis=1, keepdims=True)
    normals = points.astype(np.float32)
    points = (points + rng.normal(scale=0.01, size=points.shape)).astype(np.float32)
    ids = rng.choice(n, q, replace=False).astype(np.int32)
    dist = np.linalg.norm(points[ids][:, None] - points[None], axis=2)
    knn = np.argsort(dist, axis=1)[:, :k].astype(np.int32)
    radius = np.take_along_axis(dist, knn[:, -1:], axis=1)[:, 0].astype(np.float32)
    draws = np.stack([rng.choice(n, r, replace=False) for _ in range(q)])[None].astype(np.int32)
    arrays = ShapeArrays(points, normals, ids, knn, radius, pca_frames(points, knn, radius), draws,
                         dist.max(axis=1).astype(np.float32))
    return TrainingShape(arrays, rng.random(q).astype(np.float32))
