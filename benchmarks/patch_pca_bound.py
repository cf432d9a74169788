"""Diagnostic: how well PCA over the points a K-point patch holds can do, by noise column, against PCA over more
points: the bound a patch of K points, however far it reaches, puts on the noise it can average away.

On a dataset's test clouds (synth-val by default: never synth's test clouds), per column, the mean per-shape
unoriented RMSE (degrees, the evaluation stage's metric) of the normal of the PCA frame of each patch: the K
nearest, the K ranks of ``patch_ranks(K, reach)`` for each reach, K ranks evenly spaced over the N nearest, and
the N nearest whole, the F nearest (``--frame``), per patch, whichever of the K and the F nearest
``residual_frames`` chooses (the ``residual`` frame rule, docs/method.md §2.3) and, for each ``--band`` width W and
each ``--band-k`` k, those of the F nearest within W deviations of the k nearest's plane (``band_frames``, the
``band`` rule); with ``--smooth S``, each also over the cloud's points each replaced by the mean of its S nearest (a
pre-averaging the patch could be given). It reads the cached source and knn stores, computing them if missing.

    python benchmarks/patch_pca_bound.py [--cache C] [--dataset synth-val] [--k 128] [--reach 2 4 5] [--wide 450]
        [--frame 512] [--band 3 4 6 8] [--band-k 32 64 128] [--smooth 8]
"""
from __future__ import annotations

import argparse
import itertools
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from benchmarks._report import write_result  # noqa: E402
from pipeline.api import Workspace  # noqa: E402
from stages.app import PIPELINE, SHIPPED_MANIFEST  # noqa: E402
from stages.datasets import table_columns  # noqa: E402
from stages.ops.knn import KnnIndex  # noqa: E402
from stages.ops.metrics import rmse, unoriented_angles  # noqa: E402
from stages.ops.patches import patch_ranks  # noqa: E402
from stages.ops.pca import band_frames, patch_radius, pca_frames, residual_frames  # noqa: E402


def patch_sets(k: int, reaches: list[int], wide: int, frame: int) -> dict[str, np.ndarray]:
    """name -> (K or N,) neighbour ranks of each patch kind compared."""
    sets = {f"nearest {k}": np.arange(k)}
    sets |= {f"reach {s}x ({k} of {s * k})": patch_ranks(k, s) for s in reaches}
    sets[f"{k} spaced over {wide}"] = np.round(np.linspace(0, wide - 1, k)).astype(np.int64)
    sets[f"nearest {wide}"] = np.arange(wide)
    sets[f"nearest {frame}"] = np.arange(frame)
    return sets


def normals_of(cloud: np.ndarray, neighbours: np.ndarray, ranks: np.ndarray) -> np.ndarray:
    """(Q, 3) the PCA normal of each query's neighbours of those ranks."""
    idx = np.ascontiguousarray(neighbours[:, ranks])
    return pca_frames(cloud, idx, patch_radius(cloud, idx))[:, :, 2]


def smoothed(points: np.ndarray, s: int) -> np.ndarray:
    """(N, 3) float32: [i] the mean of point i's ``s`` nearest points (itself included)."""
    nearest = KnnIndex(points).query(np.arange(len(points), dtype=np.int64), s).idx
    return points[nearest].mean(axis=1).astype(np.float32)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cache", default=".normals-cache")
    parser.add_argument("--dataset", default="synth-val")
    parser.add_argument("--k", type=int, default=128)
    parser.add_argument("--reach", type=int, nargs="+", default=[2, 4, 5])
    parser.add_argument("--wide", type=int, default=450)
    parser.add_argument("--frame", type=int, default=512)
    parser.add_argument("--band", type=float, nargs="+", default=[3.0, 4.0, 6.0, 8.0])
    parser.add_argument("--band-k", type=int, nargs="+", default=[32, 64, 128])
    parser.add_argument("--smooth", type=int, default=None)
    args = parser.parse_args()
    ws = Workspace(PIPELINE, [SHIPPED_MANIFEST], args.cache)
    params: dict = {}  # the cached kNN at its default k (700) holds every rank compared here
    ws.run([args.dataset], only=["knn"], params=params)
    view = ws.view(args.dataset)
    sets = patch_sets(args.k, args.reach, args.wide, args.frame)
    rule = f"{args.k} or {args.frame} nearest by residual"
    table = {}
    for column in table_columns(view):
        per_shape: dict[str, list[float]] = {}
        for shape in view.groups[f"test/{column}"]:
            source = ws.open("source", args.dataset, shape, params=params)
            points, truth = source["points"], source["normals"][source["pidx"]]
            clouds = {"": points} | ({} if args.smooth is None else {f" of {args.smooth}-means": smoothed(points,
                                                                                                  args.smooth)})
            neighbours = ws.open("knn", args.dataset, shape, params=params)["idx"]
            if neighbours.shape[1] < max(len(r) and int(r[-1]) + 1 for r in sets.values()):
                raise SystemExit(f"{shape}: the knn store holds {neighbours.shape[1]} neighbours, fewer than compared")
            for (name, ranks), (suffix, cloud) in itertools.product(sets.items(), clouds.items()):
                normal = normals_of(cloud, neighbours, ranks)
                per_shape.setdefault(name + suffix, []).append(rmse(unoriented_angles(normal, truth)))
            for suffix, cloud in clouds.items():
                frames, _ = residual_frames(cloud, np.ascontiguousarray(neighbours[:, :args.k]),
                                            np.ascontiguousarray(neighbours[:, :args.frame]))
                per_shape.setdefault(rule + suffix, []).append(rmse(unoriented_angles(frames[:, :, 2], truth)))
                for narrow, width in itertools.product(args.band_k, args.band):
                    frames, _ = band_frames(cloud, np.ascontiguousarray(neighbours[:, :args.frame]), narrow,
                                            width=width)
                    per_shape.setdefault(f"{args.frame} nearest in a band of {width:g} about the {narrow} nearest's "
                                         f"plane{suffix}", []).append(rmse(unoriented_angles(frames[:, :, 2], truth)))
        table[column] = {name: round(float(np.mean(v)), 2) for name, v in per_shape.items()}
        print(column, table[column], file=sys.stderr)
    name = "patch_pca_bound" if args.smooth is None else "patch_pca_bound_smoothed"
    write_result(name, {"command": "python benchmarks/patch_pca_bound.py " + " ".join(sys.argv[1:]),
                        "dataset": args.dataset, "rmse_degrees": table})


if __name__ == "__main__":
    main()
