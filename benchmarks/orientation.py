"""Benchmark: orienting PCA normals of 100k clouds by Hoppe MST and by the neural gradient field's CPU profile.

    python -m benchmarks.orientation

Per shape (generated 100k clouds, seed 0: ``torus``, and ``torus_knot`` whose thin tube is the harder case), PCA
normals at k = 112 are computed first (not timed). Then, timed in this process:
  - ``orient_mst`` (k = 10), best of MST_REPEATS runs; on the torus also the tests' per-point BFS oracle
    (benchmarks/fixtures.py ``hoppe_loop``) once, as the reference way, with the ratio and the fraction of
    rows on which both agree;
  - ``NeuralGFConfig.cpu()``: fit and evaluation once each, then sign correction of the PCA normals.
Accuracy is the fraction of points whose oriented normal agrees with the GT normal (angle < 90 degrees) after the
SHS global flip, with the oriented RMSE (docs/method.md §1.2) over all N points. Writes
reports/benchmarks/orientation.json. The machine's cores are shared, so the load average is recorded with each run.
"""
from __future__ import annotations

import os
import platform
import sys
import time

import numpy as np
import scipy
import torch

from benchmarks._report import write_result
from benchmarks.fixtures import hoppe_loop
from stages.ops.baselines import pca_normals
from stages.ops.knn import KnnIndex
from stages.ops.metrics import oriented_angles, rmse
from stages.ops.orient_mst import orient_mst, sign_correct
from stages.synth.generate import generate_cloud
from stages.training.neural_field import NeuralGFConfig, fit_neural_gf, outward_normals

N = 100_000
PCA_K = 112
MST_K = 10
MST_REPEATS = 3
SHAPES = ("torus", "torus_knot")
REFERENCE_SHAPE = "torus"


def _accuracy(oriented: np.ndarray, gt: np.ndarray) -> dict:
    result = oriented_angles(oriented, gt, global_flip=True)
    return {
        "agree_after_global_flip": round(float(np.mean(result.angles < 90.0)), 5),
        "oriented_rmse_deg": round(rmse(result.angles), 3),
        "globally_flipped": result.flipped,
    }


def _timed(fn):
    start = time.perf_counter()
    out = fn()
    return out, time.perf_counter() - start


def _shape(name: str, config: NeuralGFConfig) -> dict:
    cloud = generate_cloud(name, f"{name}100k", n=N, seed=0)
    points, gt = cloud["points"], cloud["normals"]
    pca = pca_normals(points, KnnIndex(points).query(np.arange(N), PCA_K).idx, PCA_K)

    mst_times = []
    for _ in range(MST_REPEATS):
        mst, spent = _timed(lambda: orient_mst(points, pca, k=MST_K))
        mst_times.append(spent)
    row = {"shape": f"{name}100k", "mst": {"k": MST_K, "best_s": round(min(mst_times), 3),
                                           "times_s": [round(t, 3) for t in mst_times], **_accuracy(mst, gt)}}
    if name == REFERENCE_SHAPE:
        reference, reference_s = _timed(lambda: hoppe_loop(points, pca, MST_K))
        row["mst"]["reference_loop_s"] = round(reference_s, 3)
        row["mst"]["reference_over_ours"] = round(reference_s / min(mst_times), 2)
        row["mst"]["rows_equal_to_reference"] = round(float(np.mean((reference == mst).all(axis=1))), 5)

    model, fit_s = _timed(lambda: fit_neural_gf(points, config, seed=0))
    field, field_s = _timed(lambda: outward_normals(model, points))
    oriented, sign_s = _timed(lambda: sign_correct(pca, field))
    field_dots = np.abs(np.einsum("ij,ij->i", field.astype(np.float64), gt))
    row["neural_gf_cpu"] = {
        "fit_s": round(fit_s, 2), "evaluate_s": round(field_s, 2), "sign_correct_s": round(sign_s, 4),
        "total_s": round(fit_s + field_s + sign_s, 2), "final_loss": round(float(model.losses[-1]), 5),
        **_accuracy(oriented, gt),
        "field_within_20deg_unoriented": round(float(np.mean(field_dots > np.cos(np.radians(20)))), 4),
        "field_agree_outward": round(float(np.mean(np.einsum("ij,ij->i", field, gt) > 0)), 5),
        "load_average_after": round(os.getloadavg()[0], 2),
    }
    print(row, flush=True)
    return row


def main() -> None:
    config = NeuralGFConfig.cpu()
    load_before = round(os.getloadavg()[0], 2)
    rows = [_shape(name, config) for name in SHAPES]
    write_result("orientation", {
        "command": "python -m benchmarks.orientation",
        "clouds": f"generate_cloud(shape, shape + '100k', n={N}, seed=0); GT = the generator's clean normals",
        "input_normals": f"pca_normals at k = {PCA_K} (untimed), unoriented",
        "accuracy": "fraction of the N points with oriented angle < 90 deg after the SHS global flip "
                    "(docs/method.md §1.2)",
        "neural_gf_config": {f: getattr(config, f) for f in config.__dataclass_fields__},
        "rows": rows,
        "machine": {
            "cpus": os.cpu_count(), "torch_threads_default": torch.get_num_threads(),
            "load_average_before": load_before, "python": sys.version.split()[0], "numpy": np.__version__,
            "scipy": scipy.__version__, "torch": torch.__version__, "cuda": torch.cuda.is_available(),
            "platform": platform.platform(),
        },
    })


if __name__ == "__main__":
    main()
