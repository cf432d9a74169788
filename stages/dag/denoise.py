"""Stage ``denoise``: a test cloud denoised by each chosen normal row (stages/ops/denoise.py, docs/method.md §11) and
measured at its evaluation points against the clean twin -> points (M,N,3) f32 the denoised cloud, one per normal
row; normals (M,P,3) f32 the filtered normals at the evaluation points; before (P,) f32 the noisy evaluation points'
distance to the clean surface (``plane_distance``); after (M,P) f32 the denoised ones'; features (M,P) u1 1 where the
filtered normals' spread marks a sharp feature; edges (P,) u1 1 where the clean twin's normals mark one. attrs:
rows, methods (labels) and ``metrics`` per label (mean / RMS distance before and after, normal RMSE before and
after, feature precision and recall).

What is denoised: the whole cloud, each point carrying the row's normal at its nearest evaluation point (a row
exists at the P evaluation points only). Every normal the denoiser starts from is then the row's, so two rows differ
by their normals alone, while the neighbourhoods are the full cloud's (the evaluation subset alone, 5000 of 100k,
would be 4.5 times sparser, and the low-rank filter smooths over twice a neighbourhood's width). Measured at the
evaluation points, where the row's normals are its own. Rows: ``sources`` selects unoriented rows by identity
(stages/normal_rows.py), ``truth`` the ground-truth normals at the evaluation points; ``providers`` names the
stages whose rows it reads, so a dataset whose own network is not wanted does not train one.

Sharp-feature truth: the clean twin's normals over the clean cloud's k-neighbourhood of the clean point nearest each
evaluation point, with the threshold the detection uses on the denoised cloud.

A stage on demand: its units are those ``denoise_tables`` reads (the columns it names).
"""
from __future__ import annotations

import numpy as np
from pydantic import Field, field_validator

from pipeline.context import Context
from pipeline.stage import Dep, Output, Params, Result, Stage
from stages.normal_rows import KIND, Row, matches, parse_selectors, rows_of
from stages.ops.denoise import denoise_points, plane_distance, sharp_features
from stages.ops.knn import KnnIndex
from stages.ops.metrics import rmse, unoriented_angles
from stages.selectors import clean_twin, is_test_shape

NAME = "denoise"
VERSION = 1
TRUTH = Row("truth", name="ground truth")


class DenoiseParams(Params):
    sources: tuple[str, ...] = Field(("pca:k=112", "network", "truth"), min_length=1,
                                     description="the rows to denoise by: FAMILY[:PARAM=VALUE,...], or truth")
    providers: tuple[str, ...] = Field(("baseline", "predict", "pretrained", "imported"),
                                       description="the stages whose normal rows it reads")
    k: int = Field(32, ge=2, description="neighbours of the filtering and the position update")
    rounds: int = Field(2, ge=0)
    normal_iterations: int = Field(2, ge=0)
    shrink: float = Field(0.3, ge=0)
    sigma: float = Field(0.35, gt=0)
    position_iterations: int = Field(20, ge=0)
    step: float = Field(0.5, gt=0, le=1)
    feature_threshold: float = Field(0.05, gt=0, le=0.5, description="normal spread of a sharp feature")

    @field_validator("sources")
    @classmethod
    def _selectors(cls, sources: tuple[str, ...]) -> tuple[str, ...]:
        return parse_selectors(sources)


OUTPUTS = (Output("points", ("M", "N", 3), "float32", chunks=(1, None, None)),
           Output("normals", ("M", "P", 3), "float32", chunks=(1, None, None)),
           Output("before", ("P",), "float32"), Output("after", ("M", "P"), "float32"),
           Output("features", ("M", "P"), "uint8"), Output("edges", ("P",), "uint8"))


def _clean_edges(clean: dict, nearest: np.ndarray, params: DenoiseParams) -> np.ndarray:
    """(P,) bool: sharp features of the clean twin at the clean points ``nearest`` the evaluation points."""
    idx = KnnIndex(clean["points"]).query(nearest, min(params.k, len(clean["points"]))).idx
    return sharp_features(clean["normals"], idx, threshold=params.feature_threshold)


def _ratio(hits: int, count: int) -> float | None:
    return hits / count if count else None


def compute(ctx: Context, params: DenoiseParams) -> Result:
    source, clean_store = ctx.load("source"), ctx.load("clean")
    cloud, pidx = source["points"].astype(np.float64), source["pidx"]
    points, truth = cloud[pidx], source["normals"][pidx]
    clean = {"points": clean_store["points"], "normals": clean_store["normals"]}
    candidates = [(row, normals) for store in ctx.load_kind(KIND) for row, normals in zip(rows_of(store),
                                                                                          store["normals"])]
    rows = [(row, normals) for row, normals in [*candidates, (TRUTH, truth)]
            if any(matches(row, selector) for selector in params.sources)]
    before, nearest = plane_distance(points, clean["points"], clean["normals"])
    edges = _clean_edges(clean, nearest, params)
    spread = KnnIndex(points).query(cloud, 1).idx[:, 0]  # each point's nearest evaluation point
    spread[pidx] = np.arange(len(pidx))
    out: dict[str, list] = {"points": [], "normals": [], "after": [], "features": []}
    metrics = {}
    for row, normals in rows:
        result = denoise_points(cloud, normals[spread], k=params.k, rounds=params.rounds,
                                normal_iterations=params.normal_iterations, shrink=params.shrink,
                                position_iterations=params.position_iterations, step=params.step, sigma=params.sigma)
        moved, filtered = result.points[pidx], result.normals[pidx]
        after = plane_distance(moved, clean["points"], clean["normals"])[0]
        idx = KnnIndex(result.points).query(pidx, params.k).idx
        features = sharp_features(result.normals, idx, threshold=params.feature_threshold)
        hits = int((features & edges).sum())
        metrics[row.label] = {
            "mean_before": float(before.mean()), "rms_before": float(np.sqrt(np.mean(before ** 2))),
            "mean_after": float(after.mean()), "rms_after": float(np.sqrt(np.mean(after ** 2))),
            "rmse_before": rmse(unoriented_angles(normals, truth)),
            "rmse_after": rmse(unoriented_angles(filtered.astype(np.float32), truth)),
            "precision": _ratio(hits, int(features.sum())), "recall": _ratio(hits, int(edges.sum())),
            "features": int(features.sum()), "edges": int(edges.sum())}
        for name, value in (("points", result.points), ("normals", filtered), ("after", after),
                            ("features", features)):
            out[name].append(value)
    m, p = len(rows), len(pidx)
    arrays = {"points": np.asarray(out["points"], np.float32).reshape(m, len(cloud), 3),
              "normals": np.asarray(out["normals"], np.float32).reshape(m, p, 3),
              "before": before.astype(np.float32), "after": np.asarray(out["after"], np.float32).reshape(m, p),
              "features": np.asarray(out["features"], np.uint8).reshape(m, p), "edges": edges.astype(np.uint8)}
    return Result(arrays, {"methods": [r.label for r, _ in rows], "rows": [r.to_json() for r, _ in rows],
                           "metrics": metrics})


def reads_from(params: DenoiseParams, provider: str) -> bool:
    return provider in params.providers


STAGE = Stage(NAME, VERSION, compute, OUTPUTS, params=DenoiseParams,
              deps=(Dep("source"), Dep("source", alias="clean", members=clean_twin)),
              reads=(KIND,), reads_from=reads_from, applies=is_test_shape, on_demand=True,
              description="evaluation points denoised by each normal row, measured against the clean twin")
