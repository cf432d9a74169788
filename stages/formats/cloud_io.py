"""Reading and writing users' point clouds for ``normals estimate``.

read_cloud(path) -> points (N,3) float64 from ``.xyz`` (3 columns; PCPNet's format), ``.ply`` (ASCII or binary, read by
``stages.formats.cloud_formats``: the header is checked against the body), ``.pcd`` (PCL, ASCII or binary,
fields x y z as float32/float64) or any other file trimesh reads (OBJ, OFF, STL, GLB...: the vertices).
write_normals(path, points, normals): ``.ply`` (binary PLY with x y z nx ny nz float32) or ``.xyz`` (writes
``.xyz`` and a ``.normals`` beside it) or ``.normals`` (normals only).
"""
from __future__ import annotations

import contextlib
from pathlib import Path

import numpy as np

from pipeline.errors import InputError
from stages.formats.cloud_formats import check_off, check_stl, read_pcd, read_ply
from stages.formats.pcpnet_io import FLOAT32_MAX, parse_float_table

OUTPUT_SUFFIXES = (".ply", ".xyz", ".normals")


def _read_trimesh(path: Path) -> np.ndarray:
    import trimesh

    data = path.read_bytes()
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
    if path.is_dir():
        raise InputError(f"{path}: is a directory (expected a point cloud file)")
    if not path.is_file():
        raise InputError(f"{path}: no such file")
    readers = {".xyz": parse_float_table, ".ply": read_ply, ".pcd": read_pcd}
    reader = readers.get(path.suffix.lower())
    if reader is None:
        points = _read_trimesh(path)
    else:
        data = path.read_bytes()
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


def _write(path: Path, write) -> None:
    """``write(fh)`` into ``path`` opened for bytes. On an OS refusal (a full disk, a file size limit) the partial
    file is removed and the error names the path: a failed write into an open file carries no file name."""
    try:
        with open(path, "wb") as fh:
            write(fh)
    except OSError as exc:
        with contextlib.suppress(OSError):
            path.unlink(missing_ok=True)
        if exc.filename is None:
            raise OSError(exc.errno, exc.strerror, str(path)) from None
        raise


def write_normals(path: Path, points: np.ndarray, normals: np.ndarray) -> list[Path]:
    """Write points (N,3) and normals (N,3) by ``path``'s suffix; returns the files written."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix == ".ply":
        body = np.empty(len(points), dtype=[(n, "<f4") for n in ("x", "y", "z", "nx", "ny", "nz")])
        for i, name in enumerate(("x", "y", "z")):
            body[name] = points[:, i]
            body["n" + name] = normals[:, i]
        header = ("ply\nformat binary_little_endian 1.0\n"
                  f"element vertex {len(points)}\n"
                  + "".join(f"property float {n}\n" for n in body.dtype.names) + "end_header\n")
        _write(path, lambda fh: fh.write(header.encode("ascii") + body.tobytes()))
        return [path]
    if suffix == ".xyz":
        _write(path, lambda fh: np.savetxt(fh, points, fmt="%.6f"))
        _write(path.with_suffix(".normals"), lambda fh: np.savetxt(fh, normals, fmt="%.6f"))
        return [path, path.with_suffix(".normals")]
    if suffix == ".normals":
        _write(path, lambda fh: np.savetxt(fh, normals, fmt="%.6f"))
        return [path]
    raise InputError(f"{path}: unknown output format {suffix!r} (use .ply, .xyz or .normals)")
