"""Stage ``neural_field``: a test shape's NeuralGF gradient field (docs/method.md §5.1), fitted to the whole cloud
without GT normals, as its outward normals at the evaluation points -> normals (P,3) f32 (``source.pidx`` order,
``outward_normals`` of the fit at ``source.points[pidx]``).

What ``orient``'s ``neural_gf`` takes the sign from. The field depends on the cloud and these settings alone, so its
key is the source's, the params (``profile``: ``NeuralGFConfig.cpu()`` or ``.paper()``; ``seed``) and the torch
build and device it is fitted with: it is fitted once per cloud and reused by every model whose rows are oriented
with it. The stage is on demand: it has units only for the shapes an ``orient`` with ``neural_gf`` reads, so no
plan fits a field nobody asks for. The fit runs on one torch thread for either profile (its bits depend on the
count). attrs: ``config`` (the fit's settings), ``iterations``, ``loss_first`` / ``loss_last`` (the total loss of
the first and the last iteration).
"""
from __future__ import annotations

import dataclasses
from typing import Literal

import numpy as np
from pydantic import Field

from pipeline.context import Context
from pipeline.datasets import DatasetView
from pipeline.keys import normalise
from pipeline.stage import Dep, Output, Params, Result, Stage
from pipeline.validation import SEED_MAX
from stages.selectors import is_test_shape
from stages.training.threads import torch_build

NAME = "neural_field"
VERSION = 1


class NeuralFieldParams(Params):
    profile: Literal["cpu", "paper"] = Field("cpu", description="cpu: ~45 s per 100k cloud on CPU; paper: a GPU fit")
    seed: int = Field(2023, ge=0, le=SEED_MAX,
                      description="the fit's only source of randomness (NeuralGF's default 2023)")


OUTPUTS = (Output("normals", ("P", 3), "float32"),)


def compute(ctx: Context, params: NeuralFieldParams) -> Result:
    from stages.training.neural_field import NeuralGFConfig, fit_neural_gf, outward_normals

    source = ctx.load("source")
    cloud = source["points"]
    config = NeuralGFConfig.cpu() if params.profile == "cpu" else NeuralGFConfig.paper()
    config = dataclasses.replace(config, threads=1)
    model = fit_neural_gf(cloud, config, seed=params.seed)
    normals = outward_normals(model, cloud[source["pidx"]])
    losses = model.losses
    return Result({"normals": np.asarray(normals, dtype=np.float32)},
                  {"config": normalise(config), "iterations": int(losses.shape[0]),
                   "loss_first": float(losses[0]), "loss_last": float(losses[-1])})


def key_extra(view: DatasetView, shape: str | None, params: NeuralFieldParams) -> dict:
    """The torch build and device the field is fitted with (CUDA where torch sees one)."""
    return torch_build(uses_cuda=True)


STAGE = Stage(NAME, VERSION, compute, OUTPUTS, params=NeuralFieldParams, key_extra=key_extra,
              deps=(Dep("source"),), applies=is_test_shape, on_demand=True,
              description="a test cloud's NeuralGF gradient field: outward normals at the evaluation points")
