"""Benchmark: ways to run the cpu network's forward pass faster on a CPU, against the eager float32 pass the stages
use, side by side in this process.

The shipped cpu-profile network (stages/pretrained, K = 128, R = 192) on a generated 100k torus (5% noise) with
``--queries`` query rows, one torch thread, batches of ``BATCH`` as ``predict_normals`` runs them. Candidates:

- ``eager``: the stages' pass (``torch.inference_mode``, float32), the reference;
- ``bf16``: the same under ``torch.autocast("cpu", dtype=torch.bfloat16)`` (fast only where the CPU has bf16
  instructions, e.g. AVX512_BF16);
- ``compile``: ``torch.compile`` (inductor), its compile time reported apart;
- ``onnxruntime``: the network exported by ``torch.onnx.export`` and run by ONNX Runtime on one thread (only where
  ``onnxruntime`` is installed; it is not a dependency).

For each: patches/s (the best of ``--repeats`` passes over every query), the change of the torus's unoriented RMSE
against its ground-truth normals (the accuracy rule: at most 0.05 degrees per shape) and the largest angle between
a candidate's normal and eager's. Prints the speed ratios over eager.

    python benchmarks/forward_candidates.py [--queries 2048] [--repeats 2]

Writes reports/benchmarks/forward_candidates.json.
"""
from __future__ import annotations

import argparse
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from benchmarks._clouds import shipped_model_batches  # noqa: E402
from benchmarks._report import write_result  # noqa: E402
from stages import pretrained  # noqa: E402
from stages.model.network import to_world  # noqa: E402
from stages.ops.metrics import rmse, unoriented_angles  # noqa: E402
from stages.training.inference import BATCH, network_from_parts  # noqa: E402


class _Outputs(torch.nn.Module):
    """The network with tensor outputs (normal, rotation), as an exporter needs."""

    def __init__(self, model):
        super().__init__()
        self.model = model

    def forward(self, patch: torch.Tensor, global_sample: torch.Tensor):
        result = self.model(patch, global_sample)
        return result.normal, result.rotation


def _run(forward, batches: list) -> np.ndarray:
    """(Q,3) world normals of every batch by ``forward(patch, global_sample) -> (normal, rotation)``."""
    normals = []
    with torch.inference_mode():
        for batch in batches:
            normal, rotation = forward(batch.patch, batch.global_sample)
            normals.append(to_world(torch.as_tensor(normal).float(), torch.as_tensor(rotation).float(),
                                    batch.frames).numpy())
    return np.concatenate(normals)


def _onnxruntime(wrapped, batch):
    try:
        import onnxruntime
    except ImportError:
        return None
    path = Path(tempfile.mkdtemp()) / "network.onnx"
    torch.onnx.export(wrapped, (batch.patch, batch.global_sample), str(path), dynamo=False, opset_version=17,
                      input_names=["patch", "global_sample"], output_names=["normal", "rotation"])
    options = onnxruntime.SessionOptions()
    options.intra_op_num_threads = options.inter_op_num_threads = 1
    session = onnxruntime.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
    return lambda patch, global_sample: session.run(None, {"patch": patch.numpy(),
                                                            "global_sample": global_sample.numpy()})


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--queries", type=int, default=2048)
    parser.add_argument("--repeats", type=int, default=2)
    args = parser.parse_args()
    torch.set_num_threads(1)
    model_file, arrays, batches = shipped_model_batches("torus100k_noise_white_5.00e-02", args.queries)
    wrapped = _Outputs(network_from_parts(model_file.network, model_file.weights, model_file.layout)).eval()
    truth = arrays.normals[arrays.ids]

    def bf16(patch, global_sample):
        with torch.autocast("cpu", dtype=torch.bfloat16):
            return wrapped(patch, global_sample)

    candidates = {"eager": wrapped, "bf16": bf16}
    setup_s = {}
    started = time.perf_counter()
    compiled = torch.compile(wrapped)
    with torch.inference_mode():
        compiled(batches[0].patch, batches[0].global_sample)
    setup_s["compile"] = time.perf_counter() - started
    candidates["compile"] = compiled
    started = time.perf_counter()
    ort = _onnxruntime(wrapped, batches[0])
    if ort is not None:
        setup_s["onnxruntime"] = time.perf_counter() - started
        candidates["onnxruntime"] = ort
    seconds = {name: float("inf") for name in candidates}
    normals = {}
    for _ in range(args.repeats):
        for name, forward in candidates.items():  # interleaved: the machine is shared
            started = time.perf_counter()
            normals[name] = _run(forward, batches)
            seconds[name] = min(seconds[name], time.perf_counter() - started)
    reference = rmse(unoriented_angles(normals["eager"], truth))
    rows = {}
    for name in candidates:
        rows[name] = {"patches_per_s": round(args.queries / seconds[name], 1),
                      "speedup": round(seconds["eager"] / seconds[name], 3),
                      "rmse_change_deg": round(float(rmse(unoriented_angles(normals[name], truth)) - reference), 4),
                      "max_angle_to_eager_deg": round(float(unoriented_angles(normals[name], normals["eager"]).max()),
                                                      4)}
        if name in setup_s:
            rows[name]["setup_s"] = round(setup_s[name], 1)
        print(f"{name}: {rows[name]['speedup']}x eager, RMSE change {rows[name]['rmse_change_deg']:+.4f} deg",
              file=sys.stderr)
    write_result("forward_candidates", {
        "command": "python benchmarks/forward_candidates.py " + " ".join(sys.argv[1:]),
        "cpu": platform.processor() or platform.machine(), "cores": os.cpu_count(),
        "torch": torch.__version__, "cpu_capability": torch.backends.cpu.get_cpu_capability(),
        "model": pretrained.DEFAULT, "queries": args.queries, "batch": BATCH,
        "eager_rmse_deg": round(float(reference), 4), "candidates": rows})


if __name__ == "__main__":
    main()
