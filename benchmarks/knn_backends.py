"""Time pykdtree against scipy cKDTree(workers=-1) for kNN on a 100k cloud, and our ``knn`` against bare cKDTree.

Run from the repository root: ``python -m benchmarks.knn_backends``. Prints a table and writes
reports/benchmarks/knn_backends.json. The crossover ``stages.ops.knn.PYKDTREE_MAX_K`` cites this measurement.
Each time is the best of ``REPEATS[k]`` runs in this process; ratios, not absolute times, compare across machines.
"""
from __future__ import annotations

import os
import platform
import sys
import time

import numpy as np
import scipy
from pykdtree.kdtree import KDTree
from scipy.spatial import cKDTree

from benchmarks._report import write_result
from benchmarks.fixtures import sphere_cloud
from stages.ops.knn import PYKDTREE_MAX_K, KnnIndex, knn_backend

N = 100_000
KS = (16, 32, 64, 112, 700)
QS = (5000, 20000)
# Small-k queries take milliseconds and jitter most on a shared machine, so they get more repeats.
REPEATS = {16: 7, 32: 7, 64: 7, 112: 5, 700: 3}


def _best(fns, repeats: int) -> list[float]:
    """Best time of each callable; they take turns within every repeat so that load drift hits all alike."""
    times = [[] for _ in fns]
    for _ in range(repeats):
        for fn, spent in zip(fns, times):
            start = time.perf_counter()
            fn()
            spent.append(time.perf_counter() - start)
    return [min(spent) for spent in times]


def main() -> None:
    points = sphere_cloud(N, seed=0).astype(np.float64)
    ids = np.random.default_rng(1).permutation(N)
    scipy_tree = cKDTree(points)
    pykd_tree = KDTree(points)
    index = KnnIndex(points)
    build = dict(zip(("scipy_s", "pykdtree_s"), _best([lambda: cKDTree(points), lambda: KDTree(points)], 5)))
    rows = []
    for q in QS:
        queries = points[ids[:q]]
        for k in KS:
            scipy_s, pykdtree_s, ours_s = _best(
                [
                    lambda: scipy_tree.query(queries, k=k, workers=-1),
                    lambda: pykd_tree.query(queries, k=k),
                    lambda: index.query(ids[:q], k),
                ],
                REPEATS[k],
            )
            rows.append({
                "q": q, "k": k, "scipy_s": round(scipy_s, 4), "pykdtree_s": round(pykdtree_s, 4),
                "pykdtree_over_scipy": round(pykdtree_s / scipy_s, 3), "chosen": knn_backend(k),
                "ours_s": round(ours_s, 4), "ours_over_bare_scipy": round(ours_s / scipy_s, 3),
            })
            print(
                f"Q={q:6d} k={k:4d}  scipy {scipy_s:7.3f}s  pykdtree {pykdtree_s:7.3f}s  "
                f"pykdtree/scipy {pykdtree_s / scipy_s:5.2f}  chosen {knn_backend(k):8s}  "
                f"ours {ours_s:7.3f}s  ours/bare-scipy {ours_s / scipy_s:5.2f}",
                flush=True,
            )
    print(f"build: scipy {build['scipy_s']:.4f}s  pykdtree {build['pykdtree_s']:.4f}s")
    report = {
        "command": "python -m benchmarks.knn_backends",
        "cloud": f"{N} float64 points uniform on the unit sphere (benchmarks.fixtures.sphere_cloud, seed 0); "
                 "queries are point ids",
        "timing": f"best of REPEATS[k] = {REPEATS} runs in one process, the three ways taking turns",
        "pykdtree_max_k": PYKDTREE_MAX_K,
        "machine": {
            "cpus": os.cpu_count(), "omp_num_threads": os.environ.get("OMP_NUM_THREADS"),
            "python": sys.version.split()[0], "numpy": np.__version__, "scipy": scipy.__version__,
            "platform": platform.platform(),
        },
        "build": build,
        "rows": rows,
    }
    print(f"wrote {write_result('knn_backends', report)}")


if __name__ == "__main__":
    main()
