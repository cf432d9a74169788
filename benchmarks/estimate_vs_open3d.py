"""Benchmark: ``normals estimate --method pca --k 112`` (``stages.commands.estimate.estimate_normals``) on a 100k cloud
against Open3D's ``estimate_normals(KDTreeSearchParamKNN(112))`` on the same points, in one process: time ratio
and agreement in degrees (unoriented). Also timed: the bare scipy cKDTree kNN of every point (build and query,
``workers=-1``) that ours is built on, a floor for any estimator over that kNN. Without Open3D, the reference is
a plain per-point numpy loop (cKDTree query and ``np.linalg.eigh`` per point) on the first 2000 points, timed and
scaled to the cloud.

    python benchmarks/estimate_vs_open3d.py
    # Open3D needs Debian's libusb-1.0-0; here it ran in a venv with: pip install --no-deps open3d-cpu plotly dash

The cloud is ../shared/data/pcpnet/armadillo100k.xyz when present, else a generated 100k cloud.
Writes reports/benchmarks/estimate_vs_open3d.json.
"""
from __future__ import annotations

import os
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from benchmarks._report import write_result  # noqa: E402
from stages.ops.estimate import estimate_normals  # noqa: E402

SHARED = REPO.parent / "shared" / "data" / "pcpnet" / "armadillo100k.xyz"
K = 112


def load_points() -> tuple[str, np.ndarray]:
    if SHARED.is_file():
        from stages.formats.cloud_io import read_cloud

        return SHARED.name, read_cloud(SHARED)
    from stages.synth.generate import generate_cloud

    return "column_capital100k (generated)", generate_cloud("column_capital", "column_capital100k", seed=0)["points"]


def angles_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    a = a / np.linalg.norm(a, axis=1, keepdims=True)
    b = b / np.linalg.norm(b, axis=1, keepdims=True)
    cross = np.linalg.norm(np.cross(a, b), axis=1)
    return np.degrees(np.arctan2(cross, np.abs((a * b).sum(1))))


def best_of(fn, repeats=3):
    best, out = np.inf, None
    for _ in range(repeats):
        start = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - start)
    return best, out


def open3d_normals(points: np.ndarray):
    import open3d as o3d

    def run():
        cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
        cloud.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(K))
        return np.asarray(cloud.normals)

    return o3d.__version__, run


def numpy_loop(points: np.ndarray, count: int = 2000) -> np.ndarray:
    from scipy.spatial import cKDTree

    tree = cKDTree(points)
    out = np.empty((count, 3))
    for i in range(count):
        _, idx = tree.query(points[i], k=K)
        nb = points[idx] - points[idx].mean(axis=0)
        out[i] = np.linalg.eigh(nb.T @ nb)[1][:, 0]
    return out


def knn_alone(points: np.ndarray) -> None:
    """The kNN that our estimate is built on, alone: a bare cKDTree build and query of every point, both cores."""
    from scipy.spatial import cKDTree

    cKDTree(points).query(points, k=K, workers=-1)


def main() -> None:
    name, points = load_points()
    ours_s, ours = best_of(lambda: estimate_normals(points, "pca", K))
    knn_s, _ = best_of(lambda: knn_alone(points))
    try:
        version, run = open3d_normals(points)
        ref_s, ref = best_of(run)
        reference, compared = f"Open3D {version} estimate_normals(KDTreeSearchParamKNN({K}))", len(points)
    except ImportError:
        count = 2000
        loop_s, ref = best_of(lambda: numpy_loop(points, count), repeats=1)
        ref_s = loop_s * len(points) / count
        reference, compared = f"per-point numpy loop (timed on {count} points, scaled)", count
    diff = angles_between(ours[:compared].astype(np.float64), ref[:compared])
    write_result("estimate_vs_open3d", {
        "command": "python benchmarks/estimate_vs_open3d.py", "cloud": name, "points": len(points), "k": K,
        "cores": os.cpu_count(), "reference": reference, "ours_s": round(ours_s, 3), "reference_s": round(ref_s, 3),
        "ours_over_reference": round(ours_s / ref_s, 3), "bare_ckdtree_knn_s": round(knn_s, 3),
        "bare_ckdtree_knn_over_reference": round(knn_s / ref_s, 3),
        "agreement_degrees": {"mean": float(diff.mean()), "p99": float(np.quantile(diff, 0.99)),
                              "max": float(diff.max())},
        "target": "no slower than Open3D (ratio <= 1)"})


if __name__ == "__main__":
    main()
