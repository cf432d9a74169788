"""Stage ``orient``: consistently oriented normals of a test shape's evaluation points, from unoriented methods'
(docs/method.md §5) -> normal rows (stages/normal_rows.py): normals (M,P,3) f32, one row per (source row, method),
each an oriented identity naming its source row ("PCA (k=112) + MST", "Ours(N) [quick] + NGF-sign", ...).

``mst``: Hoppe's minimum-spanning-tree propagation over a kNN graph (``mst_k`` neighbours; per connected component
its highest point is turned to +z). ``mst_graph = cloud`` (default) builds the graph over the whole cloud, the
points between the evaluation points carrying PCA normals (``mst_bridge_k``) so the tree follows the surface at the
cloud's spacing; ``evaluation`` uses the evaluation points alone, which a 5000-of-100k subset leaves too sparse. ``neural_gf``: a neural gradient field
fitted to the whole cloud without GT normals; only the sign is taken from it, n = sign(n_field . n) n. Which
unoriented rows get oriented: ``sources`` selects, by identity, rows of every stage that provides normal rows
(``pca:k=112`` and ``network`` by default: PCA at k = 112 and every trained network).
The field is fitted on one torch thread for either profile (the fit's bits depend on the count), and with
``neural_gf`` the torch build and device enter the key.
"""
from __future__ import annotations

import dataclasses
from typing import Literal

import numpy as np
from pydantic import Field, field_validator

from pipeline.context import Context
from pipeline.datasets import DatasetView
from pipeline.stage import Dep, Params, Result, Stage
from stages.normal_rows import KIND, OUTPUT, matches, parse_selector, rows_of, rows_result
from stages.ops.estimate import estimate_normals
from stages.ops.orient_mst import graph_neighbours, orient_mst, orient_through_cloud, sign_correct
from stages.selectors import is_test_shape
from stages.training.threads import torch_build

NAME = "orient"
# 2: rows chosen by identity from every normal-rows provider; attrs ``rows`` beside ``methods``
VERSION = 2


class OrientParams(Params):
    methods: tuple[Literal["mst", "neural_gf"], ...] = Field(("mst",), min_length=1,
                                                              description="neural_gf costs ~45 s per 100k cloud on CPU")
    sources: tuple[str, ...] = Field(("pca:k=112", "network"), min_length=1,
                                     description="the rows to orient: FAMILY or FAMILY:PARAM=VALUE[,...]")
    mst_k: int = Field(10, ge=2)
    mst_graph: Literal["cloud", "evaluation"] = Field("cloud", description="the points the MST spans")
    mst_bridge_k: int = Field(112, ge=3, description="PCA k of the normals between the evaluation points")
    neural_gf_profile: Literal["cpu", "paper"] = "cpu"
    seed: int = Field(2023, ge=0)

    @field_validator("sources")
    @classmethod
    def _selectors(cls, sources: tuple[str, ...]) -> tuple[str, ...]:
        for selector in sources:
            parse_selector(selector)
        return sources


OUTPUTS = (OUTPUT,)


def compute(ctx: Context, params: OrientParams) -> Result:
    source = ctx.load("source")
    points = source["points"][source["pidx"]]
    rows = [(row, normals) for store in ctx.load_kind(KIND) for row, normals in zip(rows_of(store), store["normals"])
            if any(matches(row, selector) for selector in params.sources)]
    field = None
    if "neural_gf" in params.methods:
        from stages.training.neural_field import NeuralGFConfig, fit_neural_gf, outward_normals

        config = NeuralGFConfig.cpu() if params.neural_gf_profile == "cpu" else NeuralGFConfig.paper()
        config = dataclasses.replace(config, threads=1)
        model = fit_neural_gf(source["points"], config, seed=params.seed)
        field = outward_normals(model, points)
    mst = _mst_orienter(source["points"], source["pidx"], params) if "mst" in params.methods else None
    oriented_rows, normals = [], []
    for row, unoriented in rows:
        for method in params.methods:
            normals.append(mst(unoriented) if method == "mst" else sign_correct(unoriented, field))
            oriented_rows.append(row.oriented_by(method))
    return rows_result(oriented_rows, normals, len(points))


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
              deps=(Dep("source"),), reads=(KIND,), provides=(KIND,), applies=is_test_shape,
              description="MST or neural-gradient-field orientation of unoriented rows")
