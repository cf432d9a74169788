"""Benchmark: eq. 1 global sampling of one 100k training cloud (20000 queries, r' = 1200), ours vs version 1.

Ours: ``stages.ops.global_sampling.global_sample`` (cell-envelope proposals, docs/method.md §2.4). Reference: the
stage's version 1, kept here verbatim in substance: per row the weights of all N points and an exponential key
each (Efraimidis-Spirakis), the r smallest kept. Ours runs three times: keeping all r' ids (like for like), and
keeping the first 192 or 128, what the plan stores for the cpu and quick profiles, whose networks read no more
(version 1 drew all r' for them). All draw the same law. They run on the same cloud and queries,
in this process, alternating slice by slice so that a busy machine slows both alike; the ratio is of their summed
times. Each side runs on every core (``workers=-1``), as the stage does outside a run; in a run each unit gets its
run's share of the cores instead (``pipeline.interrupts.unit_threads``: one thread per unit with one worker per
core). Ours builds its cells and centroid order once per call, so once per slice here against once per cloud in the
stage (about 35 ms each time).

    python benchmarks/global_sampling.py [--queries 20000] [--slices 5]

Writes reports/benchmarks/global_sampling.json.
"""
from __future__ import annotations

import argparse
import os
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from benchmarks._report import write_result  # noqa: E402
from stages.ops.global_sampling import FALLOFF, FLOOR, global_sample, random_set_size  # noqa: E402
from stages.synth.generate import generate_cloud  # noqa: E402

R, BLOCK = 1200, 16
# ours keeps r' (like for like), and the R of the cpu and quick profiles (what the plan stores for them)
KEEPS = (1200, 192, 128)


def reference_global_sample(points: np.ndarray, queries: np.ndarray, r: int, seed: list[int]) -> np.ndarray:
    """Version 1 of the stage: (Q, r) ids by exponential keys over all N points per row."""
    coords = np.asarray(points, dtype=np.float64).T.copy()
    n, m = coords.shape[1], random_set_size(r)
    idx = np.empty((len(queries), r), dtype=np.int64)
    stride = max(1, n // (8 * r))

    def fill_block(start: int) -> None:
        ids = queries[start:start + BLOCK]
        squared = sum((coords[a][None, :] - coords[a, ids][:, None]) ** 2 for a in range(3))
        dist = np.sqrt(squared)
        scale = dist.max(axis=1).astype(np.float32).astype(np.float64)
        weights = np.clip(1.0 - FALLOFF * dist / scale[:, None], FLOOR, 1.0)
        for row, query in enumerate(ids):
            rng = np.random.default_rng([*seed, 0, int(query)])
            r_set = rng.choice(n, m, replace=False)
            exponential = rng.standard_exponential(n)
            keys = exponential / weights[row]
            keys[r_set] = exponential[r_set]
            bound = np.partition(keys[::stride], r - 1)[r - 1]
            candidates = np.flatnonzero(keys <= bound)
            chosen = candidates[np.argpartition(keys[candidates], r - 1)[:r]]
            chosen = chosen[np.argsort(keys[chosen])]
            if query not in chosen:
                chosen[0] = query
            idx[start + row] = chosen

    with ThreadPoolExecutor(os.cpu_count() or 1) as pool:
        list(pool.map(fill_block, range(0, len(queries), BLOCK)))
    return idx


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--queries", type=int, default=20000)
    parser.add_argument("--slices", type=int, default=5)
    args = parser.parse_args()
    name = "torus100k_noise_white_5.00e-02"
    points = generate_cloud("torus", name, n=100_000, seed=0)["points"]
    queries = np.sort(np.random.default_rng(0).choice(len(points), args.queries, replace=False))
    seed = [0, 1]
    sides = {f"ours_keep{keep}": keep for keep in KEEPS}
    times = dict.fromkeys([*sides, "reference"], 0.0)
    second_draws = {side: [] for side in times}
    for part in np.array_split(queries, args.slices):
        for side, keep in sides.items():
            start = time.perf_counter()
            ours = global_sample(points, part, R, keep=keep, seed=seed).idx[0]
            times[side] += time.perf_counter() - start
            second_draws[side].append(ours[:, 1])
        start = time.perf_counter()
        reference = reference_global_sample(points, part, R, seed)
        times["reference"] += time.perf_counter() - start
        second_draws["reference"].append(reference[:, 1])
    # Same law: the second drawn id's distance to its query, summarised for every side (a sanity check, not a test).
    distance = {side: float(np.mean(np.linalg.norm(points[np.concatenate(ids)] - points[queries], axis=1)))
                for side, ids in second_draws.items()}
    write_result("global_sampling", {
        "command": "python benchmarks/global_sampling.py" + (f" --queries {args.queries}" if args.queries != 20000
                                                              else ""),
        "cores": os.cpu_count(), "cloud": f"{name} (100k points, generated)", "queries": args.queries, "r": R,
        "sides": {side: f"ours, the first {keep} ids of each r' = {R} draw" for side, keep in sides.items()}
        | {"reference": f"version 1, all {R} ids (readers took the first R of them)"},
        "seconds": {side: round(t, 2) for side, t in times.items()},
        "us_per_row": {side: round(t / args.queries * 1e6, 1) for side, t in times.items()},
        "speedup_over_reference": {side: round(times["reference"] / times[side], 2) for side in sides},
        "mean_distance_of_second_draw": {side: round(d, 4) for side, d in distance.items()},
        "target": ">= 5x per 100k training cloud (20000 queries)",
    })


if __name__ == "__main__":
    main()
