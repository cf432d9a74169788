"""Benchmark: ``normals estimate --method pca --k 112`` (``stages.commands.estimate.estimate_normals``) on a 100k cloud
against Open3D's ``estimate_normals(KDTreeSearchParamKNN(112))`` on the same points, in one process: time ratio
and agreement in degrees (unoriented). At this size ours takes its kNN from one nanoflann query of every point
(point-cloud-utils, ``stages.ops.estimate.nanoflann_knn``). Also timed: the bare kNN of every point in the file's
order, both cores, by point-cloud-utils and by scipy's cKDTree (``workers=-1``, what ours was built on before);
Open3D visits the points in that order too, while ours queries them in Morton order, which is faster on a cloud
whose rows are shuffled, as armadillo100k's are. The ways take turns in each of ``REPEATS`` rounds, so that load
drift on a shared machine hits all alike; each time is the best round. Without Open3D, the reference is a plain
per-point numpy loop (cKDTree query and ``np.linalg.eigh`` per point) on the first 2000 points, timed and scaled
to the cloud.

    python benchmarks/estimate_vs_open3d.py
    # Open3D needs Debian's libusb-1.0-0; here it ran in a venv with:
    #   pip install --no-deps open3d-cpu plotly dash narwhals janus werkzeug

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
REPEATS = 5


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


def best_of_turns(fns: dict, repeats: int = REPEATS) -> tuple[dict, dict]:
    """Best time (s) and last output of each named callable; they take turns within every round."""
    best, out = dict.fromkeys(fns, np.inf), {}
    for _ in range(repeats):
        for name, fn in fns.items():
            start = time.perf_counter()
            out[name] = fn()
            best[name] = min(best[name], time.perf_counter() - start)
    return best, out


def open3d_normals(points: np.ndarray):
    """Open3D's version and a callable returning its (N, 3) float64 normals of points (N, 3)."""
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


def ckdtree_knn(points: np.ndarray) -> None:
    """A bare cKDTree build and query of every point (N, 3) in the file's order, both cores."""
    from scipy.spatial import cKDTree

    cKDTree(points).query(points, k=K, workers=-1)


def nanoflann_knn_alone(points: np.ndarray) -> None:
    """A bare point-cloud-utils (nanoflann) kNN of every point (N, 3) float64 in the file's order, both cores."""
    import point_cloud_utils as pcu

    pcu.k_nearest_neighbors(points, points, K, squared_distances=True, num_threads=os.cpu_count() or 1)


def main() -> None:
    from importlib.metadata import version

    name, points = load_points()
    # ours and Open3D get the cloud as read (float32 from a file) and make their float64 copies in the timing,
    # as the command does; the bare nanoflann kNN gets float64, or it would rank neighbours in float32
    as_float64 = np.ascontiguousarray(points, dtype=np.float64)
    fns = {"ours": lambda: estimate_normals(points, "pca", K), "nanoflann": lambda: nanoflann_knn_alone(as_float64),
           "ckdtree": lambda: ckdtree_knn(points)}
    try:
        o3d_version, fns["reference"] = open3d_normals(points)
        reference, compared = f"Open3D {o3d_version} estimate_normals(KDTreeSearchParamKNN({K}))", len(points)
    except ImportError:
        reference, compared = None, 2000
    times, out = best_of_turns(fns)
    ours = out["ours"]
    if reference is None:
        loop_s, loop = best_of_turns({"loop": lambda: numpy_loop(points, compared)}, repeats=1)
        times["reference"], out["reference"] = loop_s["loop"] * len(points) / compared, loop["loop"]
        reference = f"per-point numpy loop (timed on {compared} points, scaled)"
    ref_s = times["reference"]
    diff = angles_between(ours[:compared].astype(np.float64), out["reference"][:compared])
    write_result("estimate_vs_open3d", {
        "command": "python benchmarks/estimate_vs_open3d.py", "cloud": name, "points": len(points), "k": K,
        "cores": os.cpu_count(), "reference": reference,
        "ours_knn": f"one nanoflann query of every point, point-cloud-utils {version('point-cloud-utils')}",
        "timing": f"best of {REPEATS} rounds, the ways taking turns", "ours_s": round(times["ours"], 3),
        "reference_s": round(ref_s, 3), "ours_over_reference": round(times["ours"] / ref_s, 3),
        "bare_nanoflann_knn_s": round(times["nanoflann"], 3),
        "bare_nanoflann_knn_over_reference": round(times["nanoflann"] / ref_s, 3),
        "bare_ckdtree_knn_s": round(times["ckdtree"], 3),
        "bare_ckdtree_knn_over_reference": round(times["ckdtree"] / ref_s, 3),
        "agreement_degrees": {"mean": float(diff.mean()), "p99": float(np.quantile(diff, 0.99)),
                              "max": float(diff.max())},
        "target": "no slower than Open3D (ratio <= 1)"})


if __name__ == "__main__":
    main()
