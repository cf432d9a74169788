"""Benchmark: the ``predict`` stage's forward loop (``stages.training.inference.predict_normals``) vs the loop it
replaced, side by side in this process.

The shipped cpu-profile network (stages/pretrained, K = 128, R = 192) on a generated 100k torus with 5000 queries,
one torch thread as the stage runs. Previous: the old loop (``previous_predict`` below: ``torch.no_grad``, the NumPy
batch assembly of benchmarks/stream.py per batch of 64). Ours: ``predict_normals`` (``torch.inference_mode``, one
``PatchSource`` for the shape). The two must give byte-identical normals. Also timed: our batch assembly alone, its
share of the loop. The two loops alternate, twice each, and each keeps its faster pass (the machine is shared).

    python benchmarks/predict.py

Writes reports/benchmarks/predict.json.
"""
from __future__ import annotations

import os
import sys
import time
from pathlib import Path

import numpy as np
import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from benchmarks._clouds import cached_arrays  # noqa: E402
from benchmarks._report import write_result  # noqa: E402
from benchmarks.stream import previous_batch  # noqa: E402
from stages import pretrained  # noqa: E402
from stages.formats.model_file import load_model_file  # noqa: E402
from stages.ops.patches import PatchSource, ShapeArrays  # noqa: E402
from stages.training.inference import BATCH, THREADS, network_from_parts, predict_normals  # noqa: E402
from stages.training.stream import TrainingShape  # noqa: E402
from stages.training.threads import fixed_threads  # noqa: E402

QUERIES = 5000


def previous_predict(model, arrays: ShapeArrays, global_branch: bool) -> np.ndarray:
    """(Q,3) f32 world normals as predict_normals computed them before: no_grad, NumPy batches of BATCH."""
    from stages.model.network import to_world

    shapes = [TrainingShape(arrays, np.ones(len(arrays.ids), np.float32))]
    out = np.empty((len(arrays.ids), 3), dtype=np.float32)
    with torch.no_grad(), fixed_threads(THREADS):
        for start in range(0, len(arrays.ids), BATCH):
            rows = np.arange(start, min(start + BATCH, len(arrays.ids)))
            batch = previous_batch(shapes, np.zeros_like(rows), rows, np.zeros_like(rows), 1)
            result = model(torch.from_numpy(batch["patch"]),
                           torch.from_numpy(batch["global_sample"]) if global_branch else None)
            out[rows] = to_world(result.normal, result.rotation, torch.from_numpy(batch["frames"])).numpy()
    return out


def assembly_seconds(arrays: ShapeArrays) -> float:
    """Seconds our loop spends assembling its batches (PatchSource included), on THREADS threads."""
    start = time.perf_counter()
    with fixed_threads(THREADS):
        source = PatchSource([arrays])
        for first in range(0, len(arrays.ids), BATCH):
            rows = np.arange(first, min(first + BATCH, len(arrays.ids)))
            source.batch(np.zeros_like(rows), rows, np.zeros_like(rows), 1)
    return time.perf_counter() - start


def main() -> None:
    model_file = load_model_file(pretrained.card(pretrained.DEFAULT).verified_file())
    network = model_file.network
    k, r = network["patch_points"], network["global_points"]
    arrays, _ = cached_arrays("torus100k", queries=QUERIES, k=k, r_prime=model_file.r_prime, r=r)
    model = network_from_parts(network, model_file.weights, model_file.layout)
    seconds = {"ours": float("inf"), "previous": float("inf")}
    results = {}
    for _ in range(2):
        for name, run in (("previous", previous_predict), ("ours", predict_normals)):
            start = time.perf_counter()
            results[name] = run(model, arrays, network["global_branch"])
            seconds[name] = min(seconds[name], time.perf_counter() - start)
    assert results["ours"].tobytes() == results["previous"].tobytes(), "the normals differ"
    assembly = assembly_seconds(arrays)
    write_result("predict", {"command": "python benchmarks/predict.py", "cores": os.cpu_count(),
                             "threads": THREADS, "model": pretrained.DEFAULT, "k": k, "r": r, "batch": BATCH,
                             "points": len(arrays.points), "queries": QUERIES,
                             "ours_s": round(seconds["ours"], 2), "previous_s": round(seconds["previous"], 2),
                             "ours_patches_per_s": round(QUERIES / seconds["ours"], 1),
                             "previous_patches_per_s": round(QUERIES / seconds["previous"], 1),
                             "speedup": round(seconds["previous"] / seconds["ours"], 2),
                             "assembly_share": round(assembly / seconds["ours"], 4),
                             "bit_identical_to_previous": True})


if __name__ == "__main__":
    main()
