"""A toy cloud format, ``.toyxyz``, as a new format is added: this one module and one ``cloud_io.register(FORMAT)``.

A file is one point per line, ``x,y,z`` (comma separated); written, a line is ``x,y,z,nx,ny,nz``.
"""
import numpy as np

from pipeline.errors import InputError
from stages.formats.cloud_io import CloudFormat


def read(path, data: bytes) -> np.ndarray:
    """points (N, 3) float64, the first three columns of each non-empty line."""
    rows = []
    for number, line in enumerate(data.decode("ascii").splitlines(), 1):
        if line.strip():
            values = line.split(",")
            if len(values) < 3:
                raise InputError(f"{path}:{number}: expected x,y,z, found {line!r}")
            rows.append([float(v) for v in values[:3]])
    return np.array(rows, dtype=np.float64).reshape(-1, 3)


def write(points: np.ndarray, normals: np.ndarray) -> bytes:
    """N lines ``x,y,z,nx,ny,nz`` (repr of each value, so the points read back exactly)."""
    return "".join(",".join(repr(float(v)) for v in (*p, *n)) + "\n" for p, n in zip(points, normals)).encode("ascii")


FORMAT = CloudFormat(".toyxyz", read=read, write=write, note="(toy: x,y,z,nx,ny,nz)")
