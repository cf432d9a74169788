"""Stage ``confidence``: per-sample confidences of a training shape from its raw twin distances (docs/method.md §7)
-> c_s (N,) f32 = exp(-d_s / (s sigma_s)), s the clean twin's bbox diagonal; c_n (N,) f32 = exp(-d_n / sigma_n).

A sigma change recomputes only this stage and the readers of the confidence it decides: the kd-tree matching stays
cached in ``twin_match``, and ``train`` keys this stage by the one sigma its weighting reads (``Dep.keyed_by``).
"""
from __future__ import annotations

from pydantic import Field

from pipeline.context import Context
from pipeline.stage import Dep, Output, Params, Result, Stage
from stages.ops.confidence import confidence_from_distance
from stages.selectors import is_training_shape

NAME = "confidence"
VERSION = 1


class ConfidenceParams(Params):
    sigma_s: float = Field(0.05, gt=0, description="surface-inclusion sigma_S (docs/method.md §7)")
    sigma_n: float = Field(0.06, gt=0, description="normal-discrepancy sigma_N (docs/method.md §7, §9.7)")


OUTPUTS = (Output("c_s", ("N",), "float32"), Output("c_n", ("N",), "float32"))


def compute(ctx: Context, params: ConfidenceParams) -> Result:
    match = ctx.load("twin_match")
    scale = match.attrs["scale_diag"]
    return Result({"c_s": confidence_from_distance(match["d_s"], params.sigma_s, scale),
                   "c_n": confidence_from_distance(match["d_n"], params.sigma_n)},
                  {"noise": ctx.load("source").attrs["noise"], "scale": scale})


STAGE = Stage(NAME, VERSION, compute, OUTPUTS, params=ConfidenceParams, deps=(Dep("source"), Dep("twin_match")),
              applies=is_training_shape,
              description="c_S and c_N of every point of a training shape")
