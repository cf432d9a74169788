"""Stage ``orient``: consistently oriented normals of a test shape's evaluation points, from an unoriented method's
(method.md §5) -> normals (M,P,3) f32; attrs ``methods`` ("PCA (k=112) + MST", "Ours(N) + NGF-sign", ...).

``mst``: Hoppe's minimum-spanning-tree propagation over a kNN graph of the evaluation points (``mst_k``
neighbours; per connected component its highest point is turned to +z). ``neural_gf``: a neural gradient field
fitted to the whole cloud without GT normals; only the sign is taken from it, n = sign(n_field . n) n. Which
unoriented rows get oriented: ``sources`` names rows of the baseline and predict stages by their labels' prefixes.
"""
from __future__ import annotations

from typing import Literal

import numpy as np
from pydantic import Field

from pipeline.context import Context
from pipeline.stage import Dep, Output, Params, Result, Stage
from stages.baseline import is_test_shape
from stages.ops.neural_gf import NeuralGFConfig, fit_neural_gf, outward_normals
from stages.ops.orient_mst import orient_mst, sign_correct

NAME = "orient"
VERSION = 1


class OrientParams(Params):
    methods: tuple[Literal["mst", "neural_gf"], ...] = Field(("mst",), min_length=1,
                                                              description="neural_gf costs ~45 s per 100k cloud on CPU")
    sources: tuple[str, ...] = Field(("PCA (k=112)", "Ours"), min_length=1,
                                     description="label prefixes of the rows to orient")
    mst_k: int = Field(10, ge=2)
    neural_gf_profile: Literal["cpu", "paper"] = "cpu"
    seed: int = Field(2023, ge=0)


OUTPUTS = (Output("normals", ("M", "P", 3), "float32", chunks=(1, None, None)),)
SUFFIX = {"mst": "MST", "neural_gf": "NGF-sign"}


def compute(ctx: Context, params: OrientParams) -> Result:
    source = ctx.load("source")
    points = source["points"][source["pidx"]]
    rows: list[tuple[str, np.ndarray]] = []
    for alias in ("baseline", "predict"):
        store = ctx.load(alias)
        rows += [(m, n) for m, n in zip(store.attrs["methods"], store["normals"])
                 if any(m.startswith(prefix) for prefix in params.sources)]
    field = None
    if "neural_gf" in params.methods:
        config = NeuralGFConfig.cpu() if params.neural_gf_profile == "cpu" else NeuralGFConfig.paper()
        model = fit_neural_gf(source["points"], config, seed=params.seed)
        field = outward_normals(model, points)
    methods, normals = [], []
    for label, unoriented in rows:
        for method in params.methods:
            oriented = orient_mst(points, unoriented, params.mst_k) if method == "mst" else \
                sign_correct(unoriented, field)
            methods.append(f"{label} + {SUFFIX[method]}")
            normals.append(oriented)
    return Result({"normals": np.asarray(normals, dtype=np.float32).reshape(len(methods), len(points), 3)},
                  {"methods": methods})


STAGE = Stage(NAME, VERSION, compute, OUTPUTS, params=OrientParams,
              deps=(Dep("source"), Dep("baseline"), Dep("predict")), applies=is_test_shape,
              description="MST or neural-gradient-field orientation of unoriented rows")
