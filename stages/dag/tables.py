"""Stage ``tables`` (one unit per dataset): the per-shape values the paper's tables and PGP figure are made of, from
the ``evaluate`` store of every test shape (docs/method.md §1.3), so a report with nothing changed reads one store.

-> one entry per (shape, method) pair, shapes in the dataset's order and each shape's methods in its evaluate order:
method (R,) i32, index into attrs ``methods``; shape (R,) i32, index into attrs ``shapes``; metrics (R,3) f64, the
pair's rmse, oriented_rmse and cnd_rmse (attrs ``metrics``); pgp (R,T) f32, its PGP curve at attrs ``thresholds``.
attrs: methods (labels, in first-seen order) and rows (their identities, stages/normal_rows.py), shapes, columns
(shape -> the table columns whose lists hold it).
"""
from __future__ import annotations

import numpy as np

from pipeline.context import Context
from pipeline.stage import Dep, NoParams, Output, Result, Stage

NAME = "tables"
VERSION = 1
METRICS = ("rmse", "oriented_rmse", "cnd_rmse")
OUTPUTS = (
    Output("method", ("R",), "int32", fill=-1),
    Output("shape", ("R",), "int32", fill=-1),
    Output("metrics", ("R", len(METRICS)), "float64"),
    Output("pgp", ("R", "T"), "float32"),
)


def compute(ctx: Context, params: NoParams) -> Result:
    evaluated = set(ctx.dep_members("evaluate"))
    shapes = [s for s in ctx.dataset.members if s in evaluated]  # the dataset's order, as the tables list them
    methods: dict[str, dict] = {}
    method_ids, shape_ids, metrics, curves, columns = [], [], [], [], {}
    thresholds: list[int] = []
    for s, shape in enumerate(shapes):
        store = ctx.load("evaluate", shape)
        attrs = store.attrs
        columns[shape], thresholds = list(attrs["columns"]), list(attrs["thresholds"])
        for label, row, curve in zip(attrs["methods"], attrs["rows"], store["pgp"]):
            methods.setdefault(label, row)
            method_ids.append(list(methods).index(label))
            shape_ids.append(s)
            metrics.append([attrs[metric][label] for metric in METRICS])
            curves.append(curve)
    arrays = {"method": np.asarray(method_ids, np.int32), "shape": np.asarray(shape_ids, np.int32),
              "metrics": np.asarray(metrics, np.float64).reshape(-1, len(METRICS)),
              "pgp": np.asarray(curves, np.float32).reshape(len(curves), len(thresholds))}
    return Result(arrays, {"methods": list(methods), "rows": list(methods.values()), "shapes": shapes,
                           "columns": columns, "metrics": list(METRICS), "thresholds": thresholds})


STAGE = Stage(NAME, VERSION, compute, OUTPUTS, deps=(Dep("evaluate"),), scope="global",
              description="the per-shape RMSE and PGP of every method and test shape, for the report's tables")
