"""Reading and writing users' point clouds for ``normals estimate``.

read_cloud(path) -> points (N,3) float64 from ``.xyz`` (3 columns; PCPNet's format), ``.ply`` (ASCII or binary, read by
``stages.formats.cloud_formats``: the header is checked against the body), ``.pcd`` (PCL, ASCII or binary,
fields x y z as float32/float64) or any other file trimesh reads (OBJ, OFF, STL, GLB...: the vertices).
write_normals(path, points, normals): ``.ply`` (binary PLY: x y z float32, or float64 where float32 would move a
point, and nx ny nz float32) or ``.xyz`` (writes ``.xyz`` and a ``.normals`` beside it) or ``.normals`` (normals
only). Text holds each value's shortest round-trip form (``repr``: float64 points, float32 normals), so a
micrometre-scale cloud or one offset by 1e6 reads back exactly. The files are written whole or not at all, a pair
together (``pipeline.files.write_whole``), and never over the cloud read (``protect``).
"""
from __future__ import annotations

import io
from pathlib import Path

import numpy as np

from pipeline.errors import InputError
from pipeline.files import not_regular, read_regular, write_whole
from stages.formats.cloud_formats import check_off, check_stl, read_pcd, read_ply
from stages.formats.pcpnet_io import FLOAT32_MAX, parse_float_table

OUTPUT_SUFFIXES = (".ply", ".xyz", ".normals")


def _read_trimesh(path: Path) -> np.ndarray:
    import trimesh

    data = read_regular(path, InputError, "a point cloud or mesh file")
    if not data.strip():
        raise InputError(f"{path}: empty file")
    check = {".stl": check_stl, ".off": check_off}.get(path.suffix.lower())
    if check is not None:
        check(path, data)

    # trimesh raises whatever its parsers raise for a damaged or unknown file: all mean "unreadable"
    try:
        loaded = trimesh.load(path, process=False)
        if isinstance(loaded, trimesh.Scene):
            loaded = loaded.to_geometry() if hasattr(loaded, "to_geometry") else loaded.dump(concatenate=True)
        return np.asarray(getattr(loaded, "vertices", np.empty((0, 3))), dtype=np.float64)
    except Exception as exc:  # noqa: BLE001
        raise InputError(f"{path}: cannot be read as a point cloud or mesh ({type(exc).__name__}: {exc})") from None


def read_cloud(path: Path) -> np.ndarray:
    """points (N,3) float64, finite and within float32 range, N >= 1; InputError naming the file for anything
    unreadable or whose header and body disagree."""
    path = Path(path)
    problem = not_regular(path, "a point cloud file")
    if problem is not None:
        raise InputError(problem)
    readers = {".xyz": parse_float_table, ".ply": read_ply, ".pcd": read_pcd}
    reader = readers.get(path.suffix.lower())
    if reader is None:
        points = _read_trimesh(path)
    else:
        data = read_regular(path, InputError, "a point cloud file")
        if not data.strip():
            raise InputError(f"{path}: empty file")
        points = reader(path, data)
    if points.ndim != 2 or points.shape[1] != 3 or len(points) == 0:
        raise InputError(f"{path}: no points")
    bad = ~(np.abs(points) <= FLOAT32_MAX).all(axis=1)
    if bad.any():
        row = int(np.flatnonzero(bad)[0])
        what = "not finite" if not np.isfinite(points[row]).all() else "beyond float32 range"
        raise InputError(f"{path}: point {row} is {what}: {points[row].tolist()}")
    return points


def output_files(path: Path) -> list[Path]:
    """The files ``write_normals(path, ...)`` writes: ``path``, and for ``.xyz`` the ``.normals`` beside it."""
    path = Path(path)
    return [path, path.with_suffix(".normals")] if path.suffix.lower() == ".xyz" else [path]


def text_rows(values: np.ndarray) -> bytes:
    """values (N, C) float32 or float64 as N lines of C space-separated values, each the shortest text that reads
    back as the same float of its dtype (pandas writes ``repr``; 2x numpy's ``%.6f`` time, which loses digits)."""
    import pandas as pd

    out = io.StringIO()
    pd.DataFrame(values).to_csv(out, sep=" ", header=False, index=False, lineterminator="\n")
    return out.getvalue().encode("ascii")


def _ply(points: np.ndarray, normals: np.ndarray) -> bytes:
    # float32 coordinates when they hold every point exactly (a float32 input), else float64: a cloud offset by 1e6
    # moves by up to 0.03 in float32
    exact = bool((points.astype(np.float32).astype(np.float64) == points).all())
    kind, name = ("<f4", "float") if exact else ("<f8", "double")
    fields = [(a, kind) for a in "xyz"] + [("n" + a, "<f4") for a in "xyz"]
    body = np.empty(len(points), dtype=fields)
    for i, a in enumerate("xyz"):
        body[a], body["n" + a] = points[:, i], normals[:, i]
    header = ("ply\nformat binary_little_endian 1.0\n" f"element vertex {len(points)}\n"
              + "".join(f"property {name} {a}\n" for a in "xyz")
              + "".join(f"property float n{a}\n" for a in "xyz") + "end_header\n")
    return header.encode("ascii") + body.tobytes()


def write_normals(path: Path, points: np.ndarray, normals: np.ndarray, protect: tuple[Path, ...] = ()) -> list[Path]:
    """Write points (N,3) float64 and normals (N,3) float32 by ``path``'s suffix, whole or not at all; returns the
    files written. SetupError, before anything is written, if one of them is a ``protect`` file (the input)."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix == ".ply":
        writers = {path: lambda fh: fh.write(_ply(points, normals))}
    elif suffix == ".xyz":
        writers = {path: lambda fh: fh.write(text_rows(points)),
                   path.with_suffix(".normals"): lambda fh: fh.write(text_rows(normals))}
    elif suffix == ".normals":
        writers = {path: lambda fh: fh.write(text_rows(normals))}
    else:
        raise InputError(f"{path}: unknown output format {suffix!r} (use .ply, .xyz or .normals)")
    return write_whole(writers, protect=protect)
