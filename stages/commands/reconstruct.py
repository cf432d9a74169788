"""``normals reconstruct``: screened Poisson surfaces from oriented normals, one per method, compared on one shape
(the paper's application of its oriented normals; docs/method.md §5).

The surface comes from pymeshlab's screened Poisson filter (the optional extra ``pip install 'normals[poisson]'``).
Its input is a test shape's evaluation points with the normals of the oriented rows (any normal-rows provider's rows
whose identity is oriented, stages/normal_rows.py) chosen by ``--method``. Each
mesh is scored against the clean twin: the mean distance from the mesh's vertices to the clean surface (to the
tangent plane of the nearest clean point, so the cloud's own spacing does not count) and from the clean points to
the nearest vertex (coverage), both as a fraction of the clean cloud's bounding-box diagonal.
Writes ``poisson_<shape>.png`` (the meshes side by side, faces coloured by their distance to the clean cloud),
``poisson_<shape>_<n>.ply`` per method and ``poisson_<shape>.csv`` with the scores.
"""
from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
from scipy.spatial import cKDTree

from pipeline.cli import Command
from pipeline.errors import SetupError
from stages.naming import parse_shape_name
from stages.normal_rows import KIND, rows_of

DEFAULT_DEPTH = 8


def poisson_mesh(points: np.ndarray, normals: np.ndarray, depth: int = DEFAULT_DEPTH) -> tuple[np.ndarray, np.ndarray]:
    """Screened Poisson reconstruction: points (P,3) and oriented normals (P,3) -> vertices (V,3) f64, faces (F,3)
    int32. ``depth``: the octree depth (resolution 2**depth over the bounding box)."""
    try:
        import pymeshlab
    except ImportError:
        raise SetupError("Poisson reconstruction needs pymeshlab: pip install 'normals[poisson]'") from None
    meshes = pymeshlab.MeshSet()
    meshes.add_mesh(pymeshlab.Mesh(vertex_matrix=np.asarray(points, dtype=np.float64),
                                   v_normals_matrix=np.asarray(normals, dtype=np.float64)))
    meshes.generate_surface_reconstruction_screened_poisson(depth=depth, preclean=True)
    mesh = meshes.current_mesh()
    return mesh.vertex_matrix().copy(), mesh.face_matrix().astype(np.int32)


def plane_distances(queries: np.ndarray, points: np.ndarray, normals: np.ndarray) -> np.ndarray:
    """(Q,) distance of each query (Q,3) to the tangent plane of its nearest point of points (R,3), normals (R,3)."""
    nearest = cKDTree(points).query(queries, workers=-1)[1]
    unit = normals[nearest] / np.linalg.norm(normals[nearest], axis=1, keepdims=True)
    return np.abs(np.einsum("ij,ij->i", queries - points[nearest], unit))


def surface_distances(vertices: np.ndarray, points: np.ndarray, normals: np.ndarray) -> dict[str, float]:
    """Mean distance of vertices (V,3) to the surface of points (R,3) with normals (R,3), and of the points to the
    nearest vertex, both over the points' bbox diagonal."""
    diagonal = float(np.linalg.norm(np.ptp(points, axis=0)))
    to_mesh = cKDTree(vertices).query(points, workers=-1)[0]
    return {"mesh_to_clean": float(plane_distances(vertices, points, normals).mean()) / diagonal,
            "clean_to_mesh": float(to_mesh.mean()) / diagonal}


def plot_meshes(meshes: list[tuple[str, np.ndarray, np.ndarray, np.ndarray]], path: Path, title: str,
                limit: float) -> None:
    """meshes: (name, vertices (V,3), faces (F,3), per-face distance (F,)) drawn side by side, colour 0..limit."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    fig = plt.figure(figsize=(4.5 * len(meshes), 4.6))
    colours = plt.get_cmap("inferno")
    for i, (name, vertices, faces, distance) in enumerate(meshes):
        axis = fig.add_subplot(1, len(meshes), i + 1, projection="3d")
        axis.add_collection3d(Poly3DCollection(vertices[faces], facecolors=colours(np.clip(distance / limit, 0, 1)),
                                               linewidths=0))
        low, high = vertices.min(axis=0), vertices.max(axis=0)
        axis.set_xlim(low[0], high[0]), axis.set_ylim(low[1], high[1]), axis.set_zlim(low[2], high[2])
        axis.set_box_aspect(high - low + 1e-9)
        axis.view_init(elev=20, azim=30)
        axis.set_axis_off()
        axis.set_title(name, fontsize=9)
    mappable = plt.cm.ScalarMappable(cmap=colours, norm=plt.Normalize(0, limit))
    fig.colorbar(mappable, ax=fig.axes, shrink=0.6, label="face distance to the clean surface")
    fig.suptitle(title)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def oriented_rows(ws: Any, name: str, shape: str, params: dict, scheduler: str = "threads",
                  workers: int | None = None) -> tuple[dict[str, np.ndarray], list]:
    """label -> normals (P,3) of every oriented normal row of ``shape`` (from whichever stages provide normal rows,
    stages/normal_rows.py), computing what is missing; and the plan they come from."""
    providers = ws.pipeline.providers(KIND)
    plan = ws.plan([name], only=[*providers, "source"], params=params)
    if any(item.action == "run" for item in plan):
        report = ws.run(plan=plan, scheduler=scheduler, workers=workers, keep_going=True)
        if report.failures:
            first = report.failures[0]
            raise SetupError(f"cannot reconstruct: {len(report.failures)} units failed, e.g. {first.unit}: "
                             f"{first.error}")
    having = {item.unit.stage for item in plan if item.unit.member == shape}
    rows = {}
    for provider in (p for p in providers if p in having):
        store = ws.open_many(provider, name, [shape], plan=plan)[shape]
        rows.update((row.label, normals) for row, normals in zip(rows_of(store), store["normals"]) if row.oriented)
    return rows, plan


def reconstruct(ws: Any, dataset: str | None, shape: str, methods: list[str] | None, params: dict, out: Path,
                depth: int = DEFAULT_DEPTH, scheduler: str = "threads", workers: int | None = None) -> pd.DataFrame:
    """Reconstruct ``shape`` from each named oriented row (None: every row); write the meshes, figure and scores
    under ``out``; returns the scores, one row per method."""
    name = ws.dataset_names([dataset] if dataset else None)[0]
    oriented, plan = oriented_rows(ws, name, shape, params, scheduler, workers)
    available = list(oriented)
    if not available:
        raise SetupError(f"{shape}: no oriented rows; is it a test shape of {name!r}?")
    methods = methods or available
    missing = [m for m in methods if m not in available]
    if missing:
        raise SetupError(f"{shape}: no oriented row {missing[0]!r}; the oriented rows are {', '.join(available)}")
    sources = ws.open_many("source", name, sorted({shape, parse_shape_name(shape).clean_twin}), plan=plan)
    source, twin = sources[shape], sources[parse_shape_name(shape).clean_twin]
    clean, clean_normals = twin["points"], twin["normals"]
    points = source["points"][source["pidx"]]
    out.mkdir(parents=True, exist_ok=True)
    rows, drawn = [], []
    for n, method in enumerate(methods):
        vertices, faces = poisson_mesh(points, oriented[method], depth)
        scores = surface_distances(vertices, clean, clean_normals)
        face_distance = plane_distances(vertices[faces].mean(axis=1), clean, clean_normals)
        mesh_path = out / f"poisson_{shape}_{n}.ply"
        _write_ply(mesh_path, vertices, faces)
        rows.append({"method": method, "vertices": len(vertices), "faces": len(faces), **scores,
                     "mesh": mesh_path.name})
        drawn.append((f"{method}\nmesh->clean {scores['mesh_to_clean']:.4f}", vertices, faces, face_distance))
    limit = 0.003 * float(np.linalg.norm(np.ptp(clean, axis=0)))  # 0.3% of the diagonal: where the meshes differ
    plot_meshes(drawn, out / f"poisson_{shape}.png", f"{shape}: screened Poisson (depth {depth}) from "
                f"{len(points)} oriented points", limit)
    table = pd.DataFrame(rows)
    table.to_csv(out / f"poisson_{shape}.csv", index=False, float_format="%.5f")
    return table


def _write_ply(path: Path, vertices: np.ndarray, faces: np.ndarray) -> None:
    import trimesh

    trimesh.Trimesh(vertices, faces, process=False).export(path)


def _args(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--shape", required=True, help="the test shape to reconstruct")
    parser.add_argument("--method", action="append", default=[], dest="methods",
                        help="an orient row by its label, e.g. 'PCA (k=112) + MST' (repeatable; default: every row)")
    parser.add_argument("--depth", type=int, default=DEFAULT_DEPTH,
                        help=f"Poisson octree depth (default {DEFAULT_DEPTH})")
    parser.add_argument("--out", type=Path, default=None, help="folder (default reports/<dataset>)")


def cmd_reconstruct(args: argparse.Namespace, ws: Any) -> int:
    from pipeline.cli import parse_overrides

    name = ws.dataset_names([args.dataset] if args.dataset else None)[0]
    table = reconstruct(ws, name, args.shape, args.methods or None, parse_overrides(args.params),
                        args.out or Path("reports") / name, args.depth, getattr(args, "scheduler", "threads"),
                        getattr(args, "workers", None))
    print(table.to_string(index=False))
    return 0


# it computes the orient rows it reconstructs from
COMMANDS = (Command("reconstruct", "screened Poisson surfaces of one test shape from each method's oriented normals",
                    _args, cmd_reconstruct, params=True, datasets="one", compute=True),)
