"""Reading and writing users' point clouds for ``normals estimate``.

read_cloud(path) -> points (N,3) float64 from ``.xyz`` (3 columns; PCPNet's format), ``.pcd`` (PCL, ASCII or binary,
fields x y z as float32/float64) or any file trimesh reads (PLY, OBJ, OFF, STL, GLB...: the vertices).
write_normals(path, points, normals): ``.ply`` (binary PLY with x y z nx ny nz float32) or ``.xyz`` (writes
``.xyz`` and a ``.normals`` beside it) or ``.normals`` (normals only).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from pipeline.errors import InputError
from stages.pcpnet_io import parse_float_table

_PCD_TYPES = {("F", 4): "<f4", ("F", 8): "<f8", ("I", 4): "<i4", ("U", 4): "<u4", ("I", 2): "<i2", ("U", 2): "<u2",
              ("I", 1): "i1", ("U", 1): "u1"}


def _read_pcd(path: Path) -> np.ndarray:
    data = path.read_bytes()
    header: dict[str, list[str]] = {}
    offset = 0
    for number, raw in enumerate(data.splitlines(keepends=True), start=1):
        offset += len(raw)
        line = raw.decode("ascii", errors="replace").strip()
        if not line or line.startswith("#"):
            continue
        key, *values = line.split()
        header[key.upper()] = values
        if key.upper() == "DATA":
            break
    else:
        raise InputError(f"{path}: not a PCD file (no DATA line)")
    try:
        fields = header["FIELDS"]
        sizes = [int(s) for s in header["SIZE"]]
        types = header["TYPE"]
        counts = [int(c) for c in header.get("COUNT", ["1"] * len(fields))]
        n = int(header["POINTS"][0]) if "POINTS" in header else int(header["WIDTH"][0]) * int(header["HEIGHT"][0])
    except (KeyError, ValueError, IndexError):
        raise InputError(f"{path}: PCD header lacks FIELDS / SIZE / TYPE / POINTS") from None
    if not {"x", "y", "z"} <= set(fields):
        raise InputError(f"{path}: PCD fields {fields} have no x y z")
    mode = header["DATA"][0].lower()
    columns = [f if c == 1 else None for f, c in zip(fields, counts)]
    if mode == "ascii":
        table = parse_float_table(path, data[offset:], columns=sum(counts))
        starts = np.cumsum([0] + counts[:-1])
        return np.stack([table[:, starts[fields.index(a)]] for a in "xyz"], axis=1)
    if mode != "binary":
        raise InputError(f"{path}: PCD DATA {mode} is not supported (use ascii or binary)")
    try:
        dtype = np.dtype([(name or f"_pad{i}", _PCD_TYPES[(t.upper(), s)], (c,) if c > 1 else ())
                          for i, (name, t, s, c) in enumerate(zip(columns, types, sizes, counts))])
    except KeyError:
        raise InputError(f"{path}: unsupported PCD field types {types} / sizes {sizes}") from None
    if len(data) - offset < n * dtype.itemsize:
        raise InputError(f"{path}: PCD data holds fewer than the {n} points its header announces")
    records = np.frombuffer(data, dtype=dtype, count=n, offset=offset)
    return np.stack([records[a].astype(np.float64) for a in "xyz"], axis=1)


def read_cloud(path: Path) -> np.ndarray:
    """points (N,3) float64, finite, N >= 1; InputError naming the file for anything unreadable."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: no such file")
    suffix = path.suffix.lower()
    if suffix == ".xyz":
        points = parse_float_table(path, path.read_bytes())
    elif suffix == ".pcd":
        points = _read_pcd(path)
    else:
        import trimesh

        try:
            loaded = trimesh.load(path, process=False)
        # trimesh raises whatever its parsers raise for a damaged or unknown file: all mean "unreadable"
        except Exception as exc:  # noqa: BLE001
            raise InputError(f"{path}: cannot be read as a point cloud or mesh ({type(exc).__name__}: {exc})") from None
        if isinstance(loaded, trimesh.Scene):
            loaded = loaded.to_geometry() if hasattr(loaded, "to_geometry") else loaded.dump(concatenate=True)
        points = np.asarray(getattr(loaded, "vertices", np.empty((0, 3))), dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3 or len(points) == 0:
        raise InputError(f"{path}: no points")
    if not np.isfinite(points).all():
        row = int(np.flatnonzero(~np.isfinite(points).all(axis=1))[0])
        raise InputError(f"{path}: point {row} is not finite")
    return points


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
        with open(path, "wb") as fh:
            fh.write(header.encode("ascii"))
            fh.write(body.tobytes())
        return [path]
    if suffix == ".xyz":
        np.savetxt(path, points, fmt="%.6f")
        np.savetxt(path.with_suffix(".normals"), normals, fmt="%.6f")
        return [path, path.with_suffix(".normals")]
    if suffix == ".normals":
        np.savetxt(path, normals, fmt="%.6f")
        return [path]
    raise InputError(f"{path}: unknown output format {suffix!r} (use .ply, .xyz or .normals)")
