"""Stage ``pca_frames``: each query's PCA rotation of its normalised local patch (method.md §2.5)
-> frames (Q,3,3) f32, columns by decreasing variance (column 2 ~ the normal); p' = p @ frames[q]."""
from __future__ import annotations

from pipeline.context import Context
from pipeline.stage import Dep, NoParams, Output, Result, Stage
from stages.ops.pca import pca_frames

NAME = "pca_frames"
VERSION = 1
OUTPUTS = (Output("frames", ("Q", 3, 3), "float32", chunk_rows=8192),)


def compute(ctx: Context, params: NoParams) -> Result:
    knn = ctx.load("knn")
    return Result({"frames": pca_frames(ctx.load("source")["points"], knn["idx"], knn["kth"])})


STAGE = Stage(NAME, VERSION, compute, OUTPUTS, deps=(Dep("source"), Dep("knn")),
              description="PCA frame of each query's normalised patch")
