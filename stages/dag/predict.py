"""Stage ``predict``: the trained network's normals at a test shape's evaluation points -> one normal row
(stages/normal_rows.py): normals (1,P,3) f32 in the world frame (n = n'' @ R.T @ U.T, docs/method.md §9.9), family
``network`` with the train unit's label.

Each query's patch is its first K cached neighbours with the ``pca_frames`` frame, and its global sample the first
R points of draw 0 (test shapes have one draw).

The forward pass runs on one torch thread (``THREADS``), whatever the environment says: the normals then cannot
depend on the thread count, and test shapes predicted side by side by several workers do not oversubscribe the
cores. The torch build (version, CPU kernels) is part of the key.
"""
from __future__ import annotations

import numpy as np

from pipeline.context import Context
from pipeline.datasets import DatasetView
from pipeline.stage import Dep, NoParams, Result, Stage
from stages.normal_rows import KIND, OUTPUT, Row, rows_result
from stages.ops.patches import ShapeArrays
from stages.selectors import is_test_shape
from stages.training.inference import load_network, predict_normals
from stages.training.threads import torch_build

NAME = "predict"
# 2: attrs ``rows`` (the row's identity) beside ``methods``
VERSION = 2
OUTPUTS = (OUTPUT,)


def compute(ctx: Context, params: NoParams) -> Result:
    trained = ctx.load("train")
    network = trained.attrs["config"]["network"]
    k, r = network["patch_points"], network["global_points"]
    source, frames, sample = ctx.load("source"), ctx.load("pca_frames"), ctx.load("global_sampling")
    arrays = ShapeArrays(source["points"], source["normals"], ctx.load("queries")["ids"],
                         ctx.load("knn")["idx"][:, :k], frames["radius"], frames["frames"],
                         np.ascontiguousarray(sample["idx"][:1, :, :r]), sample["dmax"])
    normals = predict_normals(load_network(trained), arrays, network["global_branch"])
    return rows_result([Row("network", train=trained.attrs["label"])], normals[None], len(normals))


def key_extra(view: DatasetView, shape: str | None, params: NoParams) -> dict:
    """The torch build the normals come from (the forward pass runs on the CPU)."""
    return torch_build(uses_cuda=False)


STAGE = Stage(NAME, VERSION, compute, OUTPUTS, key_extra=key_extra,
              deps=(Dep("source"), Dep("queries"), Dep("knn"), Dep("global_sampling"), Dep("pca_frames"),
                    Dep("train")),
              applies=is_test_shape, provides=(KIND,),
              description="the trained network's normals at the evaluation points")
