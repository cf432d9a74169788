"""Stage ``evaluate``: every method's errors on one test shape, by the PCPNet-family protocol (docs/method.md §1.2-1.4)
-> unoriented (M,P) f32 degrees in [0, 90]; oriented (M,P) f32 in [0, 180] after SHS's global-flip rule; cnd (M,P)
f32, the unoriented error against the clean twin's normal at the nearest clean point (CND reference); pgp (M,T) f32
the PGP curve at thresholds 0..30 degrees. attrs: methods, rmse / oriented_rmse / cnd_rmse / flipped per method,
and the shape's table columns.
"""
from __future__ import annotations

import numpy as np

from pipeline.context import Context
from pipeline.datasets import DatasetView
from pipeline.stage import Dep, NoParams, Output, Result, Stage
from stages.ops.metrics import PGP_THRESHOLDS, cnd_reference, oriented_angles, pgp_curve, rmse, unoriented_angles
from stages.selectors import clean_twin, has_imports, is_test_shape

NAME = "evaluate"
VERSION = 1
# Stages whose store holds normals (M,P,3) at the evaluation points with attrs["methods"].
METHOD_STAGES = ("baseline", "predict", "orient", "imported")
OUTPUTS = (
    Output("unoriented", ("M", "P"), "float32"),
    Output("oriented", ("M", "P"), "float32"),
    Output("cnd", ("M", "P"), "float32"),
    Output("pgp", ("M", "T"), "float32"),
)


def _imported_shape(view: DatasetView, shape: str | None) -> list[str]:
    return [shape] if has_imports(view, shape) else []


def table_columns(view: DatasetView, shape: str) -> list[str]:
    """The test columns (``None``, ``0.12%``, ...) whose lists hold ``shape``."""
    return [group.split("/", 1)[1] for group, members in view.groups.items()
            if group.startswith("test/") and shape in members]


def compute(ctx: Context, params: NoParams) -> Result:
    source, clean = ctx.load("source"), ctx.load("clean")
    pidx = source["pidx"]
    gt = source["normals"][pidx]
    reference = cnd_reference(source["points"][pidx], clean["points"], clean["normals"])
    methods, predictions = [], []
    for alias in METHOD_STAGES:
        for store in ctx.load_all(alias).values():
            methods += store.attrs["methods"]
            predictions += list(store["normals"])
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
    attrs = {"methods": methods, "columns": table_columns(ctx.dataset, ctx.member),
             "thresholds": list(PGP_THRESHOLDS), "flipped": dict(zip(methods, flipped))}
    for name, values in (("rmse", unoriented), ("oriented_rmse", oriented), ("cnd_rmse", cnd)):
        attrs[name] = {m: rmse(v) for m, v in zip(methods, values)}
    return Result(arrays, attrs)


STAGE = Stage(NAME, VERSION, compute, OUTPUTS,
              deps=(Dep("source"), Dep("source", alias="clean", members=clean_twin), Dep("baseline"), Dep("predict"),
                    Dep("orient"), Dep("imported", members=_imported_shape)),
              applies=is_test_shape, description="per-point angle errors, per-shape RMSE and PGP of every method")
