"""Stage ``denoise_tables`` (one unit per dataset): the denoising measurements of the test clouds of the chosen
columns, one entry per (cloud, normal row), from their ``denoise`` stores (docs/method.md §11).

-> method (R,) i32, index into attrs ``methods``; shape (R,) i32, index into attrs ``shapes``; metrics (R,8) f64,
the entry's values of attrs ``metrics`` (distances in the cloud's units; RMSE in degrees; precision and recall NaN
where nothing was detected or there is no edge). attrs: methods, shapes, columns (shape -> the chosen columns whose
lists hold it).

``columns`` is empty by default: the dataset then has no unit of this stage and, since ``denoise`` is on demand,
none of that either, so a plain ``normals run`` denoises nothing. Naming columns (``-p
'denoise_tables.columns=[0.6%,1.2%]'``) asks for their clouds' ``denoise`` units and no others (``Dep.select``);
``shapes`` narrows them to some shapes.
"""
from __future__ import annotations

import numpy as np
from pydantic import Field

from pipeline.context import Context
from pipeline.datasets import DatasetView
from pipeline.errors import SetupError
from pipeline.stage import Dep, Output, Params, Result, Stage
from stages.naming import parse_shape_name

NAME = "denoise_tables"
VERSION = 1
METRICS = ("mean_before", "rms_before", "mean_after", "rms_after", "rmse_before", "rmse_after", "precision",
           "recall")
OUTPUTS = (Output("method", ("R",), "int32", fill=-1), Output("shape", ("R",), "int32", fill=-1),
           Output("metrics", ("R", len(METRICS)), "float64"))


class DenoiseTablesParams(Params):
    columns: tuple[str, ...] = Field((), description="the test columns whose clouds are denoised (none: no unit)")
    shapes: tuple[str, ...] = Field((), description="of those, the clouds of these shapes only (base names, e.g. "
                                                    "ball100k; none: every shape)")


def column_clouds(view: DatasetView, member: str | None, params: DenoiseTablesParams) -> list[str]:
    """The test clouds of ``params.columns`` (of ``params.shapes`` where given), in the dataset's order; a
    SetupError for a column the dataset lacks or a shape none of those columns holds."""
    missing = [c for c in params.columns if f"test/{c}" not in view.groups]
    if missing:
        known = [g.split("/", 1)[1] for g in view.groups if g.startswith("test/")]
        raise SetupError(f"denoise_tables.columns: dataset {view.name!r} has no column {missing[0]!r} "
                         f"(its columns: {', '.join(known)})")
    chosen = [m for m in view.members if any(m in view.groups[f"test/{c}"] for c in params.columns)]
    bases = {m: parse_shape_name(m).base for m in chosen}
    absent = [s for s in params.shapes if s not in bases.values()]
    if absent:
        raise SetupError(f"denoise_tables.shapes: no cloud of shape {absent[0]!r} in columns "
                         f"{', '.join(params.columns)} (shapes: {', '.join(sorted(set(bases.values())))})")
    return [m for m in chosen if not params.shapes or bases[m] in params.shapes]


def compute(ctx: Context, params: DenoiseTablesParams) -> Result:
    shapes = [s for s in ctx.dataset.members if s in set(ctx.dep_members("denoise"))]
    methods: list[str] = []
    method_ids, shape_ids, values = [], [], []
    for s, shape in enumerate(shapes):
        metrics = ctx.load("denoise", shape).attrs["metrics"]
        for label, measured in metrics.items():
            if label not in methods:
                methods.append(label)
            method_ids.append(methods.index(label))
            shape_ids.append(s)
            values.append([np.nan if measured[m] is None else measured[m] for m in METRICS])
    columns = {shape: [c for c in params.columns if shape in ctx.dataset.groups[f"test/{c}"]] for shape in shapes}
    return Result({"method": np.asarray(method_ids, np.int32), "shape": np.asarray(shape_ids, np.int32),
                   "metrics": np.asarray(values, np.float64).reshape(-1, len(METRICS))},
                  {"methods": methods, "shapes": shapes, "columns": columns, "metrics": list(METRICS)})


def has_columns(view: DatasetView, params: DenoiseTablesParams) -> bool:
    return bool(params.columns)


STAGE = Stage(NAME, VERSION, compute, OUTPUTS, params=DenoiseTablesParams,
              deps=(Dep("denoise", select=column_clouds),), scope="global", enabled=has_columns,
              description="the denoising measurements of the chosen columns' test clouds")
