"""Stage ``orient``: consistently oriented normals of a test shape's evaluation points, from unoriented methods'
(docs/method.md §5) -> normal rows (stages/normal_rows.py): normals (M,P,3) f32, one row per (source row, method),
each an oriented identity naming its source row ("PCA (k=112) + MST", "Ours(N) [quick] + NGF-sign", ...).

``mst``: Hoppe's minimum-spanning-tree propagation over a kNN graph (``mst_k`` neighbours; per connected component
its highest point is turned to +z). ``mst_graph = cloud`` (default) builds the graph over the whole cloud, the
points between the evaluation points carrying PCA normals (``mst_bridge_k``) so the tree follows the surface at the
cloud's spacing; ``evaluation`` uses the evaluation points alone, which a 5000-of-100k subset leaves too sparse.
``neural_gf``: only the sign is taken from a neural gradient field fitted to the whole cloud without GT normals,
n = sign(n_field . n) n. The field is the ``neural_field`` stage's store (its params: ``neural_field.profile``,
``neural_field.seed``), keyed by the cloud and those settings alone: it is fitted once per cloud and reused by every
model, and only an orient with ``neural_gf`` reads it (its Dep is conditional, and neural_field's units exist only
where one does), so an MST-only orient's key carries nothing of it. Which unoriented rows get oriented: ``sources``
selects, by identity, rows of every stage that provides normal rows (``pca:k=112`` and ``network`` by default: PCA
at k = 112 and every trained network).

``neural_gf_profile`` and ``seed`` are retired parameters (``retired_params``), held at the values that
neural_field's own parameters now carry, so that an MST-only unit's key names nothing of the field. Orient itself
uses no torch: the torch build enters through neural_field's key.
"""
from __future__ import annotations

from typing import Literal

import numpy as np
from pydantic import Field, field_validator

from pipeline.context import Context
from pipeline.errors import SetupError
from pipeline.stage import Dep, Params, Result, Retired, Stage
from stages.normal_rows import KIND, OUTPUT, Row, matches, parse_selectors, rows_of, rows_result, unmatched
from stages.ops.estimate import estimate_normals
from stages.ops.orient_mst import graph_neighbours, orient_mst, orient_through_cloud, sign_correct
from stages.selectors import is_test_shape

NAME = "orient"
# the version names how the rows are computed (the changes of each version are in the git log)
VERSION = 3


DEFAULT_SOURCES = ("pca:k=112", "network")


class OrientParams(Params):
    methods: tuple[Literal["mst", "neural_gf"], ...] = Field(
        ("mst",), min_length=1, description="neural_gf reads the neural_field stage (~45 s per 100k cloud on CPU, "
                                            "once per cloud)")
    sources: tuple[str, ...] = Field(DEFAULT_SOURCES, min_length=1,
                                     description="the rows to orient: FAMILY or FAMILY:PARAM=VALUE[,...]")
    mst_k: int = Field(10, ge=2)
    mst_graph: Literal["cloud", "evaluation"] = Field("cloud", description="the points the MST spans")
    mst_bridge_k: int = Field(112, ge=3, description="PCA k of the normals between the evaluation points")

    @field_validator("sources")
    @classmethod
    def _selectors(cls, sources: tuple[str, ...]) -> tuple[str, ...]:
        return parse_selectors(sources)


OUTPUTS = (OUTPUT,)


def compute(ctx: Context, params: OrientParams) -> Result:
    source = ctx.load("source")
    points = source["points"][source["pidx"]]
    rows = [(row, normals) for store in ctx.load_kind(KIND) for row, normals in zip(rows_of(store), store["normals"])
            if any(matches(row, selector) for selector in params.sources)]
    field = ctx.load("neural_field")["normals"] if _uses_field(params) else None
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


def _uses_field(params: OrientParams) -> bool:
    return "neural_gf" in params.methods


def refuse_unmatched_sources(sources: tuple[str, ...], rows: list[Row]) -> None:
    """SetupError for a selector of ``sources`` that selects no row that can exist (``rows``: the unoriented rows
    known at plan time, e.g. the baselines'), which would silently drop its oriented rows from Table 2. The default
    selectors are held to their family and parameter names only: a ``baseline.pca_k`` without 112 leaves them
    without a PCA row, as asked. The application calls it at plan time (stages/app.py)."""
    for selector in sources:
        problem = unmatched(selector, rows, values=sources != DEFAULT_SOURCES)
        if problem is not None:
            raise SetupError(f"orient.sources: {problem}")


STAGE = Stage(NAME, VERSION, compute, OUTPUTS, params=OrientParams,
              deps=(Dep("source"), Dep("neural_field", when=_uses_field)), reads=(KIND,), provides=(KIND,),
              applies=is_test_shape, retired_params={"neural_gf_profile": Retired("cpu", "neural_field.profile"),
                              "seed": Retired(2023, "neural_field.seed")},
              description="MST or neural-gradient-field orientation of unoriented rows")
