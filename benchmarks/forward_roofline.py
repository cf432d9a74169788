"""Benchmark: how far the cpu network's forward pass is from this CPU's float32 limit, and what that limit allows.

The shipped default network (stages/pretrained) on a generated 100k torus (5% noise), ``--queries`` query rows in
batches of ``BATCH`` on one torch thread, as ``predict_normals`` runs them, side by side in this process with

- the reference: a large square float32 matrix product (``--gemm`` rows, columns and depth) on one torch thread,
  the fastest this BLAS multiplies here and so an upper bound for any kernel the forward pass could use;
- ``normals estimate --method pca --k 112``'s computation (``estimate_normals`` on the same 100k cloud, every core).

It counts the forward pass's floating-point operations per patch (``torch.utils.flop_counter``: the matrix
products, which are all but a few percent of its work), times both sides, and prints the forward pass's rate as a
share of the reference's, the speedup any kernel at the reference's rate could give at most, and the least time
the network's normals of all 100k points could take on every core at that rate, as a multiple of PCA's time.

    python benchmarks/forward_roofline.py [--queries 1024] [--gemm 1024] [--repeats 3]

Writes reports/benchmarks/forward_roofline.json.
"""
from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import torch
from torch.utils.flop_counter import FlopCounterMode

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from benchmarks._clouds import shipped_model_batches  # noqa: E402
from benchmarks._report import write_result  # noqa: E402
from stages import pretrained  # noqa: E402
from stages.ops.estimate import estimate_normals  # noqa: E402
from stages.training.inference import BATCH, network_from_parts  # noqa: E402

CLOUD = "torus100k_noise_white_5.00e-02"


def best_seconds(run, repeats: int) -> float:
    """The fastest of ``repeats`` calls of ``run()``, after one warm-up call."""
    run()
    seconds = float("inf")
    for _ in range(repeats):
        started = time.perf_counter()
        run()
        seconds = min(seconds, time.perf_counter() - started)
    return seconds


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--queries", type=int, default=1024)
    parser.add_argument("--gemm", type=int, default=1024)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    torch.set_num_threads(1)
    model_file, arrays, patch_batches = shipped_model_batches(CLOUD, args.queries)
    model = network_from_parts(model_file.network, model_file.weights, model_file.layout)
    batches = [(batch.patch, batch.global_sample) for batch in patch_batches]

    with torch.inference_mode():
        with FlopCounterMode(display=False) as counter:
            model(*batches[0])
        flops_per_patch = counter.get_total_flops() / len(batches[0][0])

        def forward() -> None:
            for patch, global_sample in batches:
                model(patch, global_sample)

        forward_s = best_seconds(forward, args.repeats)
        n = args.gemm
        a, b = torch.randn(n, n, generator=torch.Generator().manual_seed(0)), torch.randn(n, n)
        gemm_s = best_seconds(lambda: torch.mm(a, b), args.repeats)
    forward_rate = flops_per_patch * args.queries / forward_s
    gemm_rate = 2 * n ** 3 / gemm_s
    points = arrays.points
    cores = os.cpu_count() or 1
    pca_s = best_seconds(lambda: estimate_normals(points, "pca", 112), args.repeats)
    network_bound_s = flops_per_patch * len(points) / (cores * gemm_rate)
    result = {
        "command": "python benchmarks/forward_roofline.py " + " ".join(sys.argv[1:]),
        "cores": cores, "torch": torch.__version__, "cpu_capability": torch.backends.cpu.get_cpu_capability(),
        "model": pretrained.DEFAULT, "queries": args.queries, "batch": BATCH,
        "mflop_per_patch": round(flops_per_patch / 1e6, 2),
        "forward": {"patches_per_s": round(args.queries / forward_s, 1), "gflop_per_s": round(forward_rate / 1e9, 2)},
        "reference_gemm": {"size": n, "gflop_per_s": round(gemm_rate / 1e9, 2)},
        "forward_share_of_gemm_rate": round(forward_rate / gemm_rate, 3),
        "most_speedup_at_gemm_rate": round(gemm_rate / forward_rate, 2),
        "estimate_100k": {"pca_k112_s": round(pca_s, 2), "eager_forward_s": round(len(points) / args.queries * forward_s
                                                                                    / cores, 1),
                          "forward_at_gemm_rate_s": round(network_bound_s, 1),
                          "least_ratio_to_pca": round(network_bound_s / pca_s, 1)},
    }
    print(f"forward {result['forward']['gflop_per_s']} GFLOP/s = {result['forward_share_of_gemm_rate']:.1%} of "
          f"the {n}^3 product's {result['reference_gemm']['gflop_per_s']}; 100k points at that rate on {cores} "
          f"cores: {network_bound_s:.1f} s, {result['estimate_100k']['least_ratio_to_pca']}x PCA's {pca_s:.2f} s",
          file=sys.stderr)
    write_result("forward_roofline", result)


if __name__ == "__main__":
    main()
