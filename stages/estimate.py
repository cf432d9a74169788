"""``normals estimate CLOUD``: normals for a user's own cloud by PCA or n-jet over its k nearest neighbours, or by
a trained network (``--method model --checkpoint FILE``; stages/model_file.py).

Queries are processed in blocks of neighbouring points (the kd-tree's leaf order), one block per thread at a time:
each thread runs its block's kNN and then its normals, so both cores stay busy through the whole job (the tree
query and numpy's gathers and matmuls release the GIL), memory stays bounded, and a progress bar can show large
clouds. The blocks' order never changes a normal.
"""
from __future__ import annotations

import argparse
import os
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.errors import InputError, SetupError
from stages.cloud_io import OUTPUT_SUFFIXES, read_cloud, write_normals
from stages.model_file import cloud_normals, load_model_file
from stages.ops.baselines import jet_coefficient_count, jet_normals, pca_normals
from stages.ops.knn import KnnIndex
from stages.ops.neural_gf import NeuralGFConfig, orient_neural_gf
from stages.ops.orient_mst import orient_mst
from stages.ops.pca import cloud_degeneracy

# Rows per block: measured 2000 / 5000 / 10000 on a 100k cloud at k = 112; small blocks keep the gathered
# neighbourhoods in cache and let the threads' kNN and numpy phases overlap.
BLOCK = 2000


def estimate_normals(points: np.ndarray, method: str = "pca", k: int = 112, degree: int = 2,
                     on_block=None) -> np.ndarray:
    """(N,3) float32 unit normals of points (N,3) by ``pca`` or ``jet`` over each point's k nearest neighbours
    (itself included). ``on_block(done)`` is called after each block of queries."""
    if method not in ("pca", "jet"):
        raise ValueError(f"method must be 'pca' or 'jet'; got {method!r}")
    lowest = 3 if method == "pca" else jet_coefficient_count(degree)
    if not lowest <= k <= len(points):
        raise ValueError(f"k must be in [{lowest}, N={len(points)}] for {method}; got {k}")
    index = KnnIndex(points)
    order = index.locality_order(np.arange(len(points), dtype=np.int32)).astype(np.int32)
    normals = np.empty((len(points), 3), dtype=np.float32)

    def block_normals(ids: np.ndarray) -> int:
        idx = index.query(ids, k, block=len(ids), workers=1).idx
        normals[ids] = (pca_normals(index.points, idx, k) if method == "pca"
                        else jet_normals(index.points, idx, k, degree=degree))
        return len(ids)

    with ThreadPoolExecutor(os.cpu_count() or 1) as pool:
        for done in pool.map(block_normals, [order[s:s + BLOCK] for s in range(0, len(order), BLOCK)]):
            if on_block is not None:
                on_block(done)
    return normals


def _args(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("cloud", type=Path, help=".xyz, .ply, .pcd or any file trimesh reads")
    parser.add_argument("--method", choices=("pca", "jet", "model"), default="pca",
                        help="'model': a trained network (--checkpoint FILE from `normals export-model`)")
    parser.add_argument("--checkpoint", type=Path, default=None, help="model file for --method model")
    parser.add_argument("--k", type=int, default=112, help="neighbours per point, itself included (default 112)")
    parser.add_argument("--degree", type=int, default=2, help="jet degree (default 2)")
    parser.add_argument("--orient", choices=("mst", "neural_gf"), default=None,
                        help="orient the normals consistently: Hoppe's MST, or the sign of a neural gradient field "
                             "(CPU profile, about a minute per 100k points)")
    parser.add_argument("--out", type=Path, default=None,
                        help="output .ply (points + normals), .xyz (+ .normals) or .normals; default CLOUD.normals.ply")


def cmd_estimate(args: argparse.Namespace, ws: Any) -> int:
    from rich.console import Console
    from rich.progress import Progress

    if (args.method == "model") != (args.checkpoint is not None):
        raise SetupError("--checkpoint FILE goes with --method model, and --method model needs it")
    out = args.out or args.cloud.with_name(args.cloud.stem + ".normals.ply")
    # checked before the work, so a bad --out does not cost the whole estimate
    if out.is_dir():
        raise SetupError(f"--out {out}: is a directory (expected a file name)")
    if not out.parent.is_dir():
        raise SetupError(f"--out {out}: folder {out.parent} does not exist")
    if out.suffix.lower() not in OUTPUT_SUFFIXES:
        raise SetupError(f"--out {out}: unknown output format {out.suffix!r} (use {', '.join(OUTPUT_SUFFIXES)})")
    model = load_model_file(args.checkpoint) if args.checkpoint else None
    points = read_cloud(args.cloud)
    # Refused, not warned about: every normal of such a cloud would be arbitrary, and a written file of them reads
    # as valid to whatever consumes it next.
    degenerate = cloud_degeneracy(points)
    if degenerate is not None:
        raise InputError(f"{args.cloud}: {degenerate}: no plane fits it, so normals are undefined")
    err = Console(stderr=True)
    with Progress(console=err, disable=not err.is_terminal or len(points) <= BLOCK) as progress:
        task = progress.add_task(model.label if model else f"{args.method} k={args.k}", total=len(points))
        advance = lambda n: progress.advance(task, n)  # noqa: E731
        try:
            normals = (cloud_normals(points, model, on_block=advance) if model else
                       estimate_normals(points, args.method, args.k, args.degree, on_block=advance))
        except ValueError as exc:
            raise InputError(f"{args.cloud}: {exc}") from None
    if args.orient == "mst":
        normals = orient_mst(points, normals)
    elif args.orient == "neural_gf":
        normals = orient_neural_gf(points, normals, NeuralGFConfig.cpu())
    files = write_normals(out, points, normals)
    how = (model.label if model else f"{args.method}, k={args.k}") + (
        f", oriented by {args.orient}" if args.orient else ", unoriented")
    print(f"{len(points)} normals ({how}) -> {', '.join(map(str, files))}", file=sys.stdout)
    return 0


COMMANDS = (("estimate", "normals for your own point cloud (PCA, n-jet or a trained model)", _args, cmd_estimate),)
