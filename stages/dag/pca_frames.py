"""Stage ``pca_frames``: each query's PCA rotation of its normalised local patch (docs/method.md §2.5), for a patch of
the first ``k`` cached neighbours -> frames (Q,3,3) f32, columns by decreasing variance (column 2 ~ the normal),
p' = p @ frames[q]; radius (Q,) f32 the distance to the k-th neighbour, the patch's scale.

``k`` defaults to the cached kNN's k (the paper's 700); a smaller k serves reduced training profiles from the same
kNN by prefix (neighbours are sorted, so the first k are the k nearest). ``train`` derives it from its profile, so a
user sets ``train.profile`` alone; the plan refuses a ``knn.k`` below it.
"""
from __future__ import annotations

import numpy as np
from pydantic import Field

from pipeline.context import Context
from pipeline.errors import InputError
from pipeline.stage import Dep, Derived, Output, Params, Result, Stage
from stages.ops.pca import cloud_degeneracy, patch_radius, pca_frames

NAME = "pca_frames"
VERSION = 2


class PcaFramesParams(Params):
    k: int | None = Field(None, ge=3, description="patch size; None: the cached kNN's k")


OUTPUTS = (Output("frames", ("Q", 3, 3), "float32", chunk_rows=8192), Output("radius", ("Q",), "float32"))


def compute(ctx: Context, params: PcaFramesParams) -> Result:
    knn = ctx.load("knn")
    points = ctx.load("source")["points"]
    cached = knn["idx"].shape[1]
    k = params.k or cached
    degenerate = cloud_degeneracy(points)
    if degenerate is not None:
        raise InputError(f"{ctx.member}: {degenerate}: no patch has a plane, so no frame is defined")
    idx = knn["idx"][:, :k]
    radius = knn["kth"].astype(np.float32) if k == cached else patch_radius(points, idx)
    flat = np.flatnonzero(~(radius > 0))
    if flat.size:
        raise InputError(f"{ctx.member}: the {k} nearest neighbours of point {idx[flat[0], 0]} all sit at its position "
                         f"(duplicate points; {flat.size} such queries): its patch has no radius")
    return Result({"frames": pca_frames(points, idx, radius), "radius": radius}, {"k": k})


def knn_needed(k: int | None) -> int | None:
    """The fewest cached neighbours a k-point patch takes: k (None: the patch is the cached kNN, any k fits)."""
    return k


STAGE = Stage(NAME, VERSION, compute, OUTPUTS, params=PcaFramesParams,
              deps=(Dep("source"), Dep("knn", derive=(Derived("k", ("k",), knn_needed, at_least=True),))),
              description="PCA frame and radius of each query's normalised patch")
