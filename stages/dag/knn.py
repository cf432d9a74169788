"""Stage ``knn``: the k nearest neighbours of each query -> idx (Q,k) int32 sorted by distance (the query first),
kth (Q,) f32 the distance to the k-th neighbour (the patch radius of docs/method.md §2.3).

idx[q, j] = i means point i is the j-th nearest neighbour of query q; -1 fills nothing here (k <= N is enforced).
``pca_frames`` takes a prefix of k, so the plan refuses a k below its patch size.
"""
from __future__ import annotations

import numpy as np
from pydantic import Field

from pipeline.context import Context
from pipeline.errors import InputError
from pipeline.interrupts import unit_threads
from pipeline.stage import Dep, Output, Params, Result, Stage
from stages.ops.knn import KnnIndex

NAME = "knn"
VERSION = 1


class KnnParams(Params):
    k: int = Field(700, ge=1, description="patch size K (docs/method.md §2.3)")
    block: int = Field(4096, ge=1, description="query rows per tree call (bounds memory, not the result)")


# 1024 rows x 700 ids x 4 B = 2.8 MB per chunk: the fastest write and read of 256 / 1024 / 4096 rows in
# benchmarks/store_layout.py, and a 145-row batch still reads in a few ms.
OUTPUTS = (Output("idx", ("Q", "K"), "int32", fill=-1, chunk_rows=1024), Output("kth", ("Q",), "float32"))


def compute(ctx: Context, params: KnnParams) -> Result:
    points = ctx.load("source")["points"]
    ids = ctx.load("queries")["ids"]
    if params.k > len(points):
        raise InputError(f"{ctx.member}: knn.k = {params.k} exceeds the cloud's {len(points)} points")
    found = KnnIndex(points).query(ids, params.k, block=params.block, workers=unit_threads())
    return Result({"idx": found.idx, "kth": np.ascontiguousarray(found.dist[:, -1])})


STAGE = Stage(NAME, VERSION, compute, OUTPUTS, params=KnnParams, deps=(Dep("source"), Dep("queries")),
              description="k nearest neighbours of each query, sorted, query first")
