"""Benchmark: torch intra-op threads per training, the old default (one per core) against the new one (1).

    python -m benchmarks.threads

Each measurement is a subprocess training the ``quick`` profile for STEPS batches of 32 (one epoch of a synthetic
set: 4 noisy spheres of 2000 points, 64-point patches and global samples, the quick network's sizes) with
``TrainConfig.threads`` set, and reports seconds per step after the first (warm-up) step. Scenarios:
  - one training, the machine otherwise quiet (the sync scheduler, or a lone train unit);
  - two trainings at once (two dask workers running torch units side by side);
  - each of those under load: LOAD_PROCESSES busy ``while 1: pass`` processes started by this script.
"old" is torch's default, one thread per core; "new" is max(1, cores // trainings), what the runner gives each
worker and (1) what the train stage pins. The ratio is old / new seconds per step (> 1: the new default is faster).
The machine's cores are shared, so each row records the 1-minute load average before it. Writes
reports/benchmarks/threads.json and reports/benchmarks/threads.md.
"""
from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
import time
from pathlib import Path

from benchmarks._report import REPO, write_result

STEPS = 10
LOAD_PROCESSES = 2


def _cores() -> int:
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)


def _worker(threads: int, workdir: str) -> None:
    """Train STEPS steps with ``threads`` intra-op threads; print {"s_per_step": ...} as JSON."""
    import numpy as np

    from benchmarks.fixtures import noisy_sphere_training_shape
    from stages.training.stream import TrainingShape
    from stages.training.trainer import LOG_COLUMNS, PROFILES, train

    shapes = [TrainingShape(shape.arrays, np.ones(200, np.float32))
              for shape in (noisy_sphere_training_shape(2000, 64, 64, q=200, seed=s) for s in range(4))]
    base = PROFILES["quick"]
    config = dataclasses.replace(base, epochs=1, samples_per_shape=STEPS * base.batch_size // len(shapes),
                                 threads=threads)
    _, log = train(shapes, config, Path(workdir))
    step_s = log[1:, LOG_COLUMNS.index("step_s")] + log[1:, LOG_COLUMNS.index("data_wait_s")]
    print(json.dumps({"s_per_step": float(step_s.mean()), "steps": int(len(log))}))


def _measure(threads: int, trainings: int, tmp: Path) -> float:
    """Mean seconds per step over ``trainings`` concurrent subprocesses of ``threads`` threads each."""
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        env.pop(var, None)
    procs = [subprocess.Popen([sys.executable, "-m", "benchmarks.threads", "--worker", str(threads),
                               str(tmp / f"w{threads}-{trainings}-{i}-{time.monotonic_ns()}")],
                              cwd=REPO, env=env, stdout=subprocess.PIPE, text=True) for i in range(trainings)]
    outs = [json.loads(p.communicate()[0].strip().splitlines()[-1]) for p in procs]
    return sum(o["s_per_step"] for o in outs) / len(outs)


def main() -> None:
    import tempfile

    cores = _cores()
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for load in (0, LOAD_PROCESSES):
            busy = [subprocess.Popen([sys.executable, "-c", "while 1: pass"]) for _ in range(load)]
            try:
                for trainings in (1, 2):
                    load_before = round(os.getloadavg()[0], 2)
                    new_threads = max(1, cores // trainings) if trainings > 1 else 1
                    old = _measure(cores, trainings, Path(tmp))
                    new = _measure(new_threads, trainings, Path(tmp))
                    rows.append({"busy_processes": load, "load_average_before": load_before, "trainings": trainings,
                                 "old_threads": cores,
                                 "new_threads": new_threads, "old_s_per_step": round(old, 4),
                                 "new_s_per_step": round(new, 4), "ratio_old_over_new": round(old / new, 2)})
            finally:
                for proc in busy:
                    proc.kill()
                    proc.wait()
    import torch

    result = {"cores": cores, "steps": STEPS, "torch": torch.__version__, "rows": rows}
    write_result("threads", result)
    lines = ["# Torch threads per training: old default (one per core) vs new", "",
             "`python -m benchmarks.threads` (reports/benchmarks/threads.json); quick profile, "
             f"{STEPS} steps of batch 32, {cores} cores, torch {torch.__version__}.", "",
             "| busy processes | load before | concurrent trainings | old threads | new threads | old s/step | "
             "new s/step | old / new |", "|---|---|---|---|---|---|---|---|"]
    lines += [f"| {r['busy_processes']} | {r['load_average_before']} | {r['trainings']} | {r['old_threads']} | "
              f"{r['new_threads']} | "
              f"{r['old_s_per_step']} | {r['new_s_per_step']} | {r['ratio_old_over_new']} |" for r in rows]
    (REPO / "reports" / "benchmarks" / "threads.md").write_text("\n".join(lines) + "\n")


if __name__ == "__main__":
    if len(sys.argv) == 4 and sys.argv[1] == "--worker":
        _worker(int(sys.argv[2]), sys.argv[3])
    else:
        main()
