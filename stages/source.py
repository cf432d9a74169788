"""Stage ``source``: a shape's PCPNet-format files -> points (N,3) f32, normals (N,3) f32 unit, pidx (P,) i32.

Attributes: bbox_min/bbox_max (3,), diag (bbox diagonal), n_points, base (shape name without suffixes), noise
(white-noise level from the name, 0 for clean), density (uniform / gradient / striped), clean_twin.
"""
from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np
from pydantic import Field

from pipeline.context import Context
from pipeline.datasets import DatasetView
from pipeline.errors import InputError
from pipeline.stage import Output, Params, Result, Stage
from stages.naming import parse_shape_name
from stages.pcpnet_io import check_unit_normals, parse_float_table, parse_pidx

NAME = "source"
VERSION = 1
SUFFIXES = (".xyz", ".normals", ".pidx")


class SourceParams(Params):
    normal_tolerance: float = Field(1e-3, gt=0, lt=0.5, description="|length - 1| above which a GT normal is refused")


OUTPUTS = (
    Output("points", ("N", 3), "float32"),
    Output("normals", ("N", 3), "float32"),
    Output("pidx", ("P",), "int32", fill=-1),
)


def _files(view: DatasetView, shape: str | None, params: SourceParams) -> list[Path]:
    root = Path(view.meta[shape]["root"])
    return [root / f"{shape}{suffix}" for suffix in SUFFIXES if (root / f"{shape}{suffix}").is_file()]


def _read(path: Path, meta: dict) -> bytes:
    if not path.is_file():
        list_name, line = meta["listed_in"]
        raise InputError(f"{list_name}:{line}: names shape {path.stem!r} but {path} is missing")
    data = path.read_bytes()
    expected = meta["checksums"].get(path.name)
    if expected is not None:
        actual = hashlib.sha256(data).hexdigest()
        if actual != expected:
            raise InputError(f"{path}: checksum mismatch (manifest {expected[:12]}…, file {actual[:12]}…)")
    return data


def shape_attrs(name: str, points: np.ndarray) -> dict:
    """The source attributes of a cloud: its bounding box and diagonal, and what its name says."""
    parsed = parse_shape_name(name)
    lo, hi = points.min(axis=0).astype(np.float64), points.max(axis=0).astype(np.float64)
    return {"bbox_min": lo.tolist(), "bbox_max": hi.tolist(), "diag": float(np.linalg.norm(hi - lo)),
            "n_points": int(points.shape[0]), "base": parsed.base, "noise": parsed.noise,
            "density": parsed.density, "clean_twin": parsed.clean_twin}


def compute(ctx: Context, params: SourceParams) -> Result:
    meta = ctx.dataset.meta[ctx.shape]
    root = Path(meta["root"])
    xyz_path, normals_path, pidx_path = (root / f"{ctx.shape}{s}" for s in SUFFIXES)
    points = parse_float_table(xyz_path, _read(xyz_path, meta))
    normals = parse_float_table(normals_path, _read(normals_path, meta))
    if normals.shape[0] != points.shape[0]:
        raise InputError(f"{normals_path}: {normals.shape[0]} normals for {points.shape[0]} points in {xyz_path.name}")
    normals = check_unit_normals(normals_path, normals, params.normal_tolerance)
    pidx = parse_pidx(pidx_path, _read(pidx_path, meta), points.shape[0])
    points32 = points.astype(np.float32)
    return Result({"points": points32, "normals": normals.astype(np.float32), "pidx": pidx},
                  shape_attrs(ctx.shape, points32))


STAGE = Stage(NAME, VERSION, compute, OUTPUTS, params=SourceParams, input_files=_files,
              description="PCPNet-format files -> points, normals, pidx")
