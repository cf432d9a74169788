"""Stage ``source``: a shape's cloud -> points (N,3) f32, normals (N,3) f32 unit, pidx (P,) i32.

The cloud comes from PCPNet-format files (``pcpnet_dir``) or from the PCPNet-protocol generator (``generated``: a
library or analytic shape; ``mesh_dir``: a user's mesh file), by the dataset's kind.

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
from pipeline.files import read_regular
from pipeline.stage import Output, Params, Result, Stage
from stages.formats.cloud_formats import check_declared_counts
from stages.formats.pcpnet_io import check_unit_normals, parse_float_table, parse_pidx
from stages.naming import parse_shape_name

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


def _origin(meta: dict) -> tuple[str, str]:
    """A generated cloud's origin and where: ``library``/``analytic`` and a shape name, or ``file`` and a path."""
    origin, _, where = meta["source"].partition(":")
    return origin, where


def _files(view: DatasetView, shape: str | None, params: SourceParams) -> list[Path]:
    meta = view.meta[shape]
    if meta["kind"] == "pcpnet_dir":
        root = Path(meta["root"])
        return [root / f"{shape}{suffix}" for suffix in SUFFIXES if (root / f"{shape}{suffix}").is_file()]
    origin, where = _origin(meta)
    return [Path(where)] if origin == "file" and Path(where).is_file() else []


def _generator_settings(view: DatasetView, shape: str | None, params: SourceParams) -> dict | None:
    """What decides a generated cloud besides its name: origin, N, P, seed, the generator's code version and the
    versions of the libraries that shape its geometry."""
    from stages.synth import generator_identity

    meta = view.meta[shape]
    if meta["kind"] == "pcpnet_dir":
        return None
    origin, _ = _origin(meta)
    return {"origin": origin if origin == "file" else meta["source"], "points": meta["points"], "pidx": meta["pidx"],
            "seed": meta["seed"], "generator": generator_identity()}


def _read(path: Path, meta: dict) -> bytes:
    if not path.exists():
        list_name, line = meta["listed_in"]
        raise InputError(f"{list_name}:{line}: names shape {path.stem!r} but {path} is missing")
    data = read_regular(path, InputError)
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


def _generate(shape: str, meta: dict) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    from stages.synth.generate import generate_cloud, load_mesh

    origin, where = _origin(meta)
    if origin == "file":
        check_declared_counts(Path(where))
        try:
            source = load_mesh(where)
        except ValueError as exc:
            raise InputError(str(exc)) from None
    else:
        source = where
    cloud = generate_cloud(source, shape, n=meta["points"], seed=meta["seed"], pidx_count=meta["pidx"])
    return cloud["points"], cloud["normals"], cloud["pidx"]


def _read_pcpnet(shape: str, meta: dict, params: SourceParams) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    root = Path(meta["root"])
    xyz_path, normals_path, pidx_path = (root / f"{shape}{s}" for s in SUFFIXES)
    points = parse_float_table(xyz_path, _read(xyz_path, meta))
    normals_data = _read(normals_path, meta)
    normals = parse_float_table(normals_path, normals_data)
    if normals.shape[0] != points.shape[0]:
        raise InputError(f"{normals_path}: {normals.shape[0]} normals for {points.shape[0]} points in {xyz_path.name}")
    normals = check_unit_normals(normals_path, normals, params.normal_tolerance, normals_data)
    pidx = parse_pidx(pidx_path, _read(pidx_path, meta), points.shape[0])
    return points.astype(np.float32), normals.astype(np.float32), pidx


def compute(ctx: Context, params: SourceParams) -> Result:
    meta = ctx.dataset.meta[ctx.member]
    read = _read_pcpnet if meta["kind"] == "pcpnet_dir" else lambda s, m, p: _generate(s, m)
    points, normals, pidx = read(ctx.member, meta, params)
    return Result({"points": points, "normals": normals, "pidx": pidx}, shape_attrs(ctx.member, points))


STAGE = Stage(NAME, VERSION, compute, OUTPUTS, params=SourceParams, input_files=_files, key_extra=_generator_settings,
              description="PCPNet-format files or the generator -> points, normals, pidx")
