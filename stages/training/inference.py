"""A trained network applied to points: rebuilt from its flat weights, run over patches in fixed-size batches on
one torch thread, for a cached test shape (stage ``predict``) or a user's whole cloud (``normals estimate``).

One thread (``THREADS``), whatever the environment says: the normals then cannot depend on the thread count, and
test shapes predicted side by side by several workers do not oversubscribe the cores. The whole-cloud
``cloud_normals`` uses every core by predicting its blocks in as many threads, each still on one torch thread, so
its normals are those of one thread (checked byte for byte). Not two torch threads per forward pass instead: they
gave the same bits here, but on a busy 2-core machine ran the cpu network 7x slower than one (30 vs 206 patches/s),
where two block threads ran no slower than one (30-32 s against 32-35 s for a 6000-point cloud at load 4.4).
The batches are fixed-size because the bits do depend on the batch size (a batch of 7 differs from one of 64 by
1 ulp; 16, 32, 64 and 128 agree).
The forward pass is what costs: the batch's gathers (``stages.ops.patches.PatchSource``, built once per call) are
about 0.4% of it, and ``torch.inference_mode`` gives the same bits as ``no_grad``; reports/benchmarks/predict.json.
``cloud_normals`` estimates a whole cloud: per block of points (kd-tree leaf order) the K-point patches and their
PCA frames, the eq. 1 global draws (r' ids, the first R used, as the stages do), and the network's normals.
"""
from __future__ import annotations

import os
from collections.abc import Sequence

import numpy as np

from pipeline.interrupts import check_interrupted
from stages.formats.model_file import ModelFile
from stages.ops.global_sampling import global_sample
from stages.ops.knn import KnnIndex
from stages.ops.patches import PatchSource, ShapeArrays, patch_ranks
from stages.ops.pca import pca_frames, ruled_frames
from stages.training.threads import fixed_threads
from stages.training.trainer import patch_setting

# Patches per forward pass: on one thread 64 is the fastest of 16-128 for the cpu-profile network (375 patches/s
# against 343 at 32 and 282 at 128, bigger activations falling out of cache); it decides the bits of the last,
# partial batch, so it stays fixed.
BATCH = 64
THREADS = 1


def load_network(store):
    """The trained network of a ``train`` store, in eval mode on the CPU."""
    return network_from_parts(store.attrs["config"]["network"], store["weights"], store.attrs["layout"])


def network_from_parts(network: dict, weights: np.ndarray, layout: list[dict]):
    """The network of config ``network`` (TrainConfig.network as JSON) with the flat weights (W,) of ``layout``."""
    from stages.model.config import NetworkConfig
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
    source = PatchSource([arrays])
    with torch.inference_mode(), fixed_threads(THREADS):
        for start in range(0, len(arrays.ids), BATCH):
            check_interrupted()
            rows = np.arange(start, min(start + BATCH, len(arrays.ids)))
            batch = source.batch(np.zeros_like(rows), rows, np.zeros_like(rows), 1)
            result = model(batch.patch, batch.global_sample if global_branch else None)
            out[rows] = to_world(result.normal, result.rotation, batch.frames).numpy()
    return out


# Points per block of a whole cloud: bounds the gathered patches' memory.
BLOCK = 1024


def cloud_normals(points: np.ndarray, model_file: ModelFile, *, seed: int | Sequence[int] = 0,
                  on_block=None, workers: int | None = None) -> np.ndarray:
    """(N,3) f32 world-frame normals of every point of ``points`` (N,3) by the network of ``model_file``.
    ``seed``: the global draws' entropy (a stage's [global_sampling.seed, crc32(shape)] repeats its draws).
    ``workers``: blocks in flight at once, each in its own thread on one torch thread (None: one per core); a
    block's normals are the same whichever thread computes it, so the result does not depend on ``workers``.
    ``on_block(points)`` is called after each block, in order."""
    from concurrent.futures import ThreadPoolExecutor

    network = model_file.network
    k, r = network["patch_points"], network["global_points"]
    setting = patch_setting(network)
    reach, frame_k = setting["reach"], setting["frame_k"]
    widest = max(reach * k, frame_k or 0)
    if len(points) < widest:
        raise ValueError(f"the model's patches span {widest} points; the cloud has only {len(points)}")
    ranks = patch_ranks(k, reach)
    spread = reach == 1 or setting["scale"] == "spread"
    model = network_from_parts(network, model_file.weights, model_file.layout)
    index = KnnIndex(points)
    order = index.locality_order(np.arange(len(points), dtype=np.int64))
    zeros = np.zeros((len(points), 3), dtype=np.float32)  # GT normals: unknown, and unused by a prediction

    def block(start: int) -> tuple[np.ndarray, np.ndarray]:
        ids = order[start:start + BLOCK]
        found = index.query(ids, widest, workers=1)
        knn = found.idx[:, :k] if reach == 1 else np.ascontiguousarray(found.idx[:, ranks])
        framed, radius = (knn, found.dist[:, reach * k - 1]) if spread else (found.idx[:, :k], found.dist[:, k - 1])
        if setting["frame_rule"] in ("residual", "band"):
            frames = ruled_frames(setting["frame_rule"], points, framed, found.idx[:, :frame_k],
                                  width=setting["band_width"], band_k=setting["band_k"])
        else:
            framed, fitted = (framed, radius) if frame_k is None else (found.idx[:, :frame_k],
                                                                        found.dist[:, frame_k - 1])
            frames = pca_frames(points, np.ascontiguousarray(framed), fitted)
        sample = global_sample(points, ids, model_file.r_prime, keep=r, draws=1, seed=seed, workers=1)
        arrays = ShapeArrays(points, zeros, ids, knn, radius, frames, np.ascontiguousarray(sample.idx[:, :, :r]),
                             sample.dmax)
        return ids, predict_normals(model, arrays, network["global_branch"])

    normals = np.empty((len(points), 3), dtype=np.float32)
    with ThreadPoolExecutor(workers or os.cpu_count() or 1) as pool:
        for ids, found_normals in pool.map(block, range(0, len(points), BLOCK)):
            normals[ids] = found_normals
            if on_block is not None:
                on_block(len(ids))
    return normals
