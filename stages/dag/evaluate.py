"""Stage ``evaluate``: the errors of every normal row on one test shape (the rows of every stage that provides them,
stages/normal_rows.py), by the PCPNet-family protocol (docs/method.md §1.2-1.4) -> unoriented (M,P) f32 degrees in
[0, 90]; oriented (M,P) f32 in [0, 180] after SHS's global-flip rule; cnd (M,P) f32, the unoriented error against
the clean twin's normal at the nearest clean point (CND reference); pgp (M,T) f32 the PGP curve at thresholds 0..30
degrees. attrs: methods (the rows' labels) and rows (their identities), rmse / oriented_rmse / cnd_rmse / flipped
per method, and the shape's table columns.
"""
from __future__ import annotations

import numpy as np

from pipeline.context import Context
from pipeline.datasets import DatasetView
from pipeline.stage import Dep, NoParams, Output, Result, Stage
from stages.normal_rows import KIND, rows_of
from stages.ops.metrics import PGP_THRESHOLDS, cnd_reference, oriented_angles, pgp_curve, rmse, unoriented_angles
from stages.selectors import clean_twin, is_test_shape

NAME = "evaluate"
# bumped whenever the same inputs would give other bytes, so no store of other code is reused (the git log of this
# file says what each bump changed)
VERSION = 2
OUTPUTS = (
    Output("unoriented", ("M", "P"), "float32"),
    Output("oriented", ("M", "P"), "float32"),
    Output("cnd", ("M", "P"), "float32"),
    Output("pgp", ("M", "T"), "float32"),
)


def table_columns(view: DatasetView, shape: str) -> list[str]:
    """The test columns (``None``, ``0.12%``, ...) whose lists hold ``shape``."""
    return [group.split("/", 1)[1] for group, members in view.groups.items()
            if group.startswith("test/") and shape in members]


def compute(ctx: Context, params: NoParams) -> Result:
    source, clean = ctx.load("source"), ctx.load("clean")
    pidx = source["pidx"]
    gt = source["normals"][pidx]
    reference = cnd_reference(source["points"][pidx], clean["points"], clean["normals"])
    rows, predictions = [], []
    for store in ctx.load_kind(KIND):
        rows += rows_of(store)
        predictions += list(store["normals"])
    methods = [row.label for row in rows]
    unoriented, oriented, cnd, pgp, flipped = [], [], [], [], []
    for pred in predictions:
        unoriented.append(unoriented_angles(pred, gt))
        result = oriented_angles(pred, gt, global_flip=True)
        oriented.append(result.angles)
        flipped.append(bool(result.flipped))
        cnd.append(unoriented_angles(pred, reference))
        pgp.append(pgp_curve(unoriented[-1]))
    arrays = {name: np.asarray(values, dtype=np.float32).reshape(len(methods), -1)
              for name, values in (("unoriented", unoriented), ("oriented", oriented), ("cnd", cnd), ("pgp", pgp))}
    attrs = {"methods": methods, "rows": [row.to_json() for row in rows],
             "columns": table_columns(ctx.dataset, ctx.member), "thresholds": list(PGP_THRESHOLDS),
             "flipped": dict(zip(methods, flipped))}
    for name, values in (("rmse", unoriented), ("oriented_rmse", oriented), ("cnd_rmse", cnd)):
        attrs[name] = {m: rmse(v) for m, v in zip(methods, values)}
    return Result(arrays, attrs)


STAGE = Stage(NAME, VERSION, compute, OUTPUTS,
              deps=(Dep("source"), Dep("source", alias="clean", members=clean_twin)), reads=(KIND,),
              applies=is_test_shape, description="per-point angle errors, per-shape RMSE and PGP of every method")
