"""Benchmark: the share of a cpu-profile training step spent waiting for its batch, on this machine.

The trainer (stages/training/trainer.py) times every step in two parts: ``data_wait_s``, from the end of the last
step until the next batch is in hand (the patch stream: gathers, frames, global samples), and ``step_s``, the
forward and backward pass and the optimiser step. This runs it as the ``train`` stage would, the ``cpu`` profile
(K = 128, R = 192, batches of 64, one torch thread, no DataLoader workers) on ``--shapes`` generated 100k clouds
(cached arrays as the stages store them: benchmarks/_clouds.py), for ``--steps`` steps of one epoch, and prints the
share sum(wait) / sum(wait + step) with the median per step. Training's own bits are not the point here: the
profile's whole setting is kept but for the epoch's length.

    python benchmarks/data_wait.py [--steps 60] [--shapes 2]

Writes reports/benchmarks/data_wait.json.
"""
from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import tempfile
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from benchmarks._clouds import cached_arrays  # noqa: E402
from benchmarks._report import write_result  # noqa: E402
from stages.dag.train import TrainParams, train_config  # noqa: E402
from stages.training.stream import TrainingShape  # noqa: E402
from stages.training.trainer import LOG_COLUMNS, train  # noqa: E402

NAMES = ("torus100k_noise_white_5.00e-02", "torus100k")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=60)
    parser.add_argument("--shapes", type=int, default=2, choices=range(1, len(NAMES) + 1))
    args = parser.parse_args()
    base = train_config(TrainParams(profile="cpu", epochs=1))
    per_shape = -(-args.steps * base.batch_size // args.shapes)
    config = dataclasses.replace(base, samples_per_shape=per_shape)
    network = config.network
    shapes = []
    for name in NAMES[:args.shapes]:
        arrays, _ = cached_arrays(name, queries=max(per_shape, 4000), k=network.patch_points, r_prime=1200,
                                  r=network.global_points)
        shapes.append(TrainingShape(arrays, np.ones(len(arrays.ids), np.float32)))
    with tempfile.TemporaryDirectory() as workdir:
        _, log = train(shapes, config, Path(workdir))
    wait, step = log[:, LOG_COLUMNS.index("data_wait_s")], log[:, LOG_COLUMNS.index("step_s")]
    share = float(wait.sum() / (wait.sum() + step.sum()))
    print(f"data wait: {100 * share:.2f}% of {len(log)} cpu-profile steps (median step {np.median(step):.3f} s, "
          f"median wait {np.median(wait) * 1000:.1f} ms)", file=sys.stderr)
    write_result("data_wait", {
        "command": "python benchmarks/data_wait.py " + " ".join(sys.argv[1:]), "cores": os.cpu_count(),
        "profile": "cpu", "batch_size": config.batch_size, "threads": config.threads, "workers": config.workers,
        "patch_points": network.patch_points, "global_points": network.global_points, "shapes": args.shapes,
        "steps": len(log), "data_wait_share": round(share, 4),
        "median_step_share": round(float(np.median(wait / (wait + step))), 4),
        "median_step_s": round(float(np.median(step)), 4), "median_wait_s": round(float(np.median(wait)), 5)})


if __name__ == "__main__":
    main()
