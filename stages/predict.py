"""Stage ``predict``: the trained network's normals at a test shape's evaluation points -> normals (1,P,3) f32 in
the world frame (n = n'' @ R.T @ U.T, method.md §9.9); attrs ``methods`` = [the train unit's label].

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
from pipeline.interrupts import check_interrupted
from pipeline.stage import Dep, NoParams, Output, Result, Stage
from stages.baseline import is_test_shape
from stages.ops.patches import ShapeArrays, assemble
from stages.training.threads import fixed_threads, torch_build

NAME = "predict"
VERSION = 1
OUTPUTS = (Output("normals", ("M", "P", 3), "float32", chunks=(1, None, None)),)
# Patches per forward pass. On 2 CPU threads 64 runs 1.5x faster than 256 (bigger activations fall out of cache:
# 240 vs 155 patches/s per thread, measured on synth's cpu-profile model); the normals are the same for any size.
BATCH = 64
THREADS = 1


def load_network(store):
    """The trained network of a ``train`` store, in eval mode on the CPU."""
    return network_from_parts(store.attrs["config"]["network"], store["weights"], store.attrs["layout"])


def network_from_parts(network: dict, weights: np.ndarray, layout: list[dict]):
    """The network of config ``network`` (TrainConfig.network as JSON) with the flat weights (W,) of ``layout``."""
    from stages.model.network import NetworkConfig
    from stages.training.trainer import TrainConfig, build_model, load_state

    network = dict(network)
    network["qstn_widths"] = tuple(network["qstn_widths"])
    model = build_model(TrainConfig(network=NetworkConfig(**network)))
    load_state(model, np.asarray(weights, dtype=np.float32), layout)
    return model.eval()


def predict_normals(model, arrays: ShapeArrays, global_branch: bool) -> np.ndarray:
    """(Q,3) f32 world normals of every query row of ``arrays`` (draw 0)."""
    import torch

    from stages.model.network import to_world

    out = np.empty((len(arrays.ids), 3), dtype=np.float32)
    with torch.no_grad(), fixed_threads(THREADS):
        for start in range(0, len(arrays.ids), BATCH):
            check_interrupted()
            rows = np.arange(start, min(start + BATCH, len(arrays.ids)))
            batch = assemble(arrays, rows, np.zeros_like(rows), 1)
            result = model(torch.from_numpy(batch.patch),
                           torch.from_numpy(batch.global_sample) if global_branch else None)
            out[rows] = to_world(result.normal, result.rotation, torch.from_numpy(batch.frames)).numpy()
    return out


def compute(ctx: Context, params: NoParams) -> Result:
    trained = ctx.load("train")
    network = trained.attrs["config"]["network"]
    k, r = network["patch_points"], network["global_points"]
    source, frames, sample = ctx.load("source"), ctx.load("pca_frames"), ctx.load("global_sampling")
    arrays = ShapeArrays(source["points"], source["normals"], ctx.load("queries")["ids"],
                         ctx.load("knn")["idx"][:, :k], frames["radius"], frames["frames"],
                         np.ascontiguousarray(sample["idx"][:1, :, :r]), sample["dmax"])
    normals = predict_normals(load_network(trained), arrays, network["global_branch"])
    return Result({"normals": normals[None]}, {"methods": [trained.attrs["label"]]})


def key_extra(view: DatasetView, shape: str | None, params: NoParams) -> dict:
    """The torch build the normals come from (the forward pass runs on the CPU)."""
    return torch_build(uses_cuda=False)


STAGE = Stage(NAME, VERSION, compute, OUTPUTS, key_extra=key_extra,
              deps=(Dep("source"), Dep("queries"), Dep("knn"), Dep("global_sampling"), Dep("pca_frames"),
                    Dep("train")),
              applies=is_test_shape, description="the trained network's normals at the evaluation points")
