"""Stage ``source``: a shape's cloud -> points (N,3) f32, normals (N,3) f32 unit, pidx (P,) i32.

The cloud is read by the dataset's kind (``stages.datasets``: PCPNet-format files for ``pcpnet_dir``, the
PCPNet-protocol generator for ``generated`` and ``mesh_dir``), which also says which files and settings decide it
(the key's input files and extra).

Attributes: bbox_min/bbox_max (3,), diag (bbox diagonal), n_points, base (shape name without suffixes), noise
(white-noise level from the name, 0 for clean), density (uniform / gradient / striped), clean_twin.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
from pydantic import Field

from pipeline.context import Context
from pipeline.datasets import DatasetView
from pipeline.stage import Output, Params, Result, Stage
from stages.datasets import kind_of
from stages.naming import parse_shape_name

NAME = "source"
VERSION = 1


class SourceParams(Params):
    normal_tolerance: float = Field(1e-3, gt=0, lt=0.5, description="|length - 1| above which a GT normal is refused")


OUTPUTS = (
    Output("points", ("N", 3), "float32"),
    Output("normals", ("N", 3), "float32"),
    Output("pidx", ("P",), "int32", fill=-1),
)


def _files(view: DatasetView, shape: str | None, params: SourceParams) -> list[Path]:
    meta = view.meta[shape]
    return list(kind_of(meta).input_files(shape, meta))


def _key_extra(view: DatasetView, shape: str | None, params: SourceParams) -> dict | None:
    meta = view.meta[shape]
    return kind_of(meta).key_extra(shape, meta)


def shape_attrs(name: str, points: np.ndarray) -> dict:
    """The source attributes of a cloud: its bounding box and diagonal, and what its name says."""
    parsed = parse_shape_name(name)
    lo, hi = points.min(axis=0).astype(np.float64), points.max(axis=0).astype(np.float64)
    return {"bbox_min": lo.tolist(), "bbox_max": hi.tolist(), "diag": float(np.linalg.norm(hi - lo)),
            "n_points": int(points.shape[0]), "base": parsed.base, "noise": parsed.noise,
            "density": parsed.density, "clean_twin": parsed.clean_twin}


def compute(ctx: Context, params: SourceParams) -> Result:
    meta = ctx.dataset.meta[ctx.member]
    points, normals, pidx = kind_of(meta).read(ctx.member, meta, params)
    return Result({"points": points, "normals": normals, "pidx": pidx}, shape_attrs(ctx.member, points))


STAGE = Stage(NAME, VERSION, compute, OUTPUTS, params=SourceParams, input_files=_files, key_extra=_key_extra,
              description="PCPNet-format files or the generator -> points, normals, pidx")
