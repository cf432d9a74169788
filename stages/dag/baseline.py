"""Stage ``baseline``: classical normals of a test shape's evaluation points from its cached kNN (docs/method.md §6)
-> normal rows (stages/normal_rows.py): normals (M,P,3) f32, one row per method, PCA at each ``pca_k`` (family
``pca``, params k) and n-jet at ``jet_k`` (family ``jet``, params k and degree), in that order. One kNN at the largest
k serves the smaller ones by prefix.
"""
from __future__ import annotations

import numpy as np
from pydantic import Field

from pipeline.context import Context
from pipeline.errors import InputError
from pipeline.stage import Dep, Params, Result, Stage
from stages.normal_rows import KIND, OUTPUT, Row, rows_result
from stages.ops.baselines import jet_normals, pca_normals
from stages.selectors import is_test_shape

NAME = "baseline"
# bumped whenever the same inputs would give other bytes, so no store of other code is reused (the git log of this
# file says what each bump changed)
VERSION = 3


class BaselineParams(Params):
    pca_k: tuple[int, ...] = Field((18, 112, 450), min_length=1, description="PCA neighbourhoods (small/medium/large)")
    jet_k: int = Field(112, ge=6)
    jet_degree: int = Field(2, ge=1, le=4)


OUTPUTS = (OUTPUT,)


def method_rows(params: BaselineParams) -> list[Row]:
    """The identities of the rows, in the order ``compute`` stacks them."""
    return ([Row("pca", {"k": k}) for k in params.pca_k]
            + [Row("jet", {"k": params.jet_k, "degree": params.jet_degree})])


def compute(ctx: Context, params: BaselineParams) -> Result:
    points = ctx.load("source")["points"]
    idx = ctx.load("knn")["idx"]
    largest = max(*params.pca_k, params.jet_k)
    if largest > idx.shape[1]:
        raise InputError(f"{ctx.member}: baseline k = {largest} needs knn.k >= {largest}; the cached kNN has "
                         f"k = {idx.shape[1]}")
    normals = [pca_normals(points, idx, k) for k in params.pca_k]
    normals.append(jet_normals(points, idx, params.jet_k, degree=params.jet_degree))
    return rows_result(method_rows(params), np.stack(normals), len(idx))


STAGE = Stage(NAME, VERSION, compute, OUTPUTS, params=BaselineParams, deps=(Dep("source"), Dep("knn")),
              applies=is_test_shape, provides=(KIND,), description="PCA and n-jet normals of the evaluation points")
