"""Stage ``orient``: consistently oriented normals of a test shape's evaluation points, from an unoriented method's
(docs/method.md §5) -> normals (M,P,3) f32; attrs ``methods`` ("PCA (k=112) + MST", "Ours(N) + NGF-sign", ...).

``mst``: Hoppe's minimum-spanning-tree propagation over a kNN graph (``mst_k`` neighbours; per connected component
its highest point is turned to +z). ``mst_graph = cloud`` (default) builds the graph over the whole cloud, the
points between the evaluation points carrying PCA normals (``mst_bridge_k``) so the tree follows the surface at the
cloud's spacing; ``evaluation`` uses the evaluation points alone, which a 5000-of-100k subset leaves too sparse. ``neural_gf``: a neural gradient field
fitted to the whole cloud without GT normals; only the sign is taken from it, n = sign(n_field . n) n. Which
unoriented rows get oriented: ``sources`` names rows of the baseline and predict stages by their labels' prefixes.
The field is fitted on one torch thread for either profile (the fit's bits depend on the count), and with
``neural_gf`` the torch build and device enter the key.
"""
from __future__ import annotations

import dataclasses
from typing import Literal

import numpy as np
from pydantic import Field

from pipeline.context import Context
from pipeline.datasets import DatasetView
from pipeline.stage import Dep, Output, Params, Result, Stage
from stages.ops.estimate import estimate_normals
from stages.ops.orient_mst import graph_neighbours, orient_mst, orient_through_cloud, sign_correct
from stages.selectors import is_test_shape
from stages.training.neural_field import NeuralGFConfig, fit_neural_gf, outward_normals
from stages.training.threads import torch_build

NAME = "orient"
VERSION = 1


class OrientParams(Params):
    methods: tuple[Literal["mst", "neural_gf"], ...] = Field(("mst",), min_length=1,
                                                              description="neural_gf costs ~45 s per 100k cloud on CPU")
    sources: tuple[str, ...] = Field(("PCA (k=112)", "Ours"), min_length=1,
                                     description="label prefixes of the rows to orient")
    mst_k: int = Field(10, ge=2)
    mst_graph: Literal["cloud", "evaluation"] = Field("cloud", description="the points the MST spans")
    mst_bridge_k: int = Field(112, ge=3, description="PCA k of the normals between the evaluation points")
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
        config = dataclasses.replace(config, threads=1)
        model = fit_neural_gf(source["points"], config, seed=params.seed)
        field = outward_normals(model, points)
    mst = _mst_orienter(source["points"], source["pidx"], params) if "mst" in params.methods else None
    methods, normals = [], []
    for label, unoriented in rows:
        for method in params.methods:
            oriented = mst(unoriented) if method == "mst" else sign_correct(unoriented, field)
            methods.append(f"{label} + {SUFFIX[method]}")
            normals.append(oriented)
    return Result({"normals": np.asarray(normals, dtype=np.float32).reshape(len(methods), len(points), 3)},
                  {"methods": methods})


def _mst_orienter(cloud: np.ndarray, pidx: np.ndarray, params: OrientParams):
    """normals (P,3) at cloud[pidx] -> MST-oriented (P,3); the graph and bridge normals are built once per shape."""
    if params.mst_graph == "evaluation":
        points = cloud[pidx]
        neighbours = graph_neighbours(points, params.mst_k)
        return lambda normals: orient_mst(points, normals, params.mst_k, neighbours=neighbours)
    bridge = estimate_normals(cloud, "pca", params.mst_bridge_k)
    neighbours = graph_neighbours(cloud, params.mst_k)
    return lambda normals: orient_through_cloud(cloud, pidx, normals, bridge, params.mst_k, neighbours=neighbours)


def key_extra(view: DatasetView, shape: str | None, params: OrientParams) -> dict | None:
    """With ``neural_gf``: the torch build and device the field is fitted with (MST alone uses no torch)."""
    return torch_build(uses_cuda=True) if "neural_gf" in params.methods else None


STAGE = Stage(NAME, VERSION, compute, OUTPUTS, params=OrientParams, key_extra=key_extra,
              deps=(Dep("source"), Dep("baseline"), Dep("predict")), applies=is_test_shape,
              description="MST or neural-gradient-field orientation of unoriented rows")
