"""Stage ``twin_match``: every point of a training shape matched to its clean twin (docs/method.md §7, §8)
-> d_s (N,) f32 distance to the nearest clean point; nearest (N,) i32 its id in the twin; d_n (N,) f32 the
normalised unoriented angle to the twin's normal there, in [0, 1]; cnd_normals (N,3) f32 the twin's normal there
(the CND-corrected target). The twin is the name cut at ``_noise_white_``; a clean shape is its own twin.

Only raw distances live here (no confidence is computed), so a new sigma (stage ``confidence``) costs no kd-tree
query.
"""
from __future__ import annotations

from pipeline.context import Context
from pipeline.stage import Dep, NoParams, Output, Result, Stage
from stages.naming import parse_shape_name
from stages.ops.confidence import corrected_normals, index_correspondence, normal_discrepancy, surface_distance
from stages.selectors import clean_twin, is_training_shape

NAME = "twin_match"
VERSION = 1
OUTPUTS = (
    Output("d_s", ("N",), "float32"),
    Output("nearest", ("N",), "int32", fill=-1),
    Output("d_n", ("N",), "float32"),
    Output("cnd_normals", ("N", 3), "float32"),
)


def compute(ctx: Context, params: NoParams) -> Result:
    noisy, clean = ctx.load("source"), ctx.load("clean")
    surface = surface_distance(noisy["points"], clean["points"])
    d_n = normal_discrepancy(noisy["normals"], clean["normals"], surface.nearest)
    attrs = {"clean_twin": parse_shape_name(ctx.member).clean_twin, "scale_diag": clean.attrs["diag"]}
    if noisy.attrs["noise"] > 0 and len(noisy["points"]) == len(clean["points"]):
        # docs/method.md §7: never rely on index correspondence, but record whether it holds
        lmax = max(b - a for a, b in zip(clean.attrs["bbox_min"], clean.attrs["bbox_max"]))
        check = index_correspondence(noisy["points"], clean["points"], noisy.attrs["noise"] * lmax / 12 ** 0.5)
        attrs["index_correspondence"] = bool(check.corresponds)
    return Result({"d_s": surface.d_s, "nearest": surface.nearest, "d_n": d_n,
                   "cnd_normals": corrected_normals(clean["normals"], surface.nearest)}, attrs)


STAGE = Stage(NAME, VERSION, compute, OUTPUTS, deps=(Dep("source"), Dep("source", alias="clean", members=clean_twin)),
              applies=is_training_shape, description="nearest clean-twin point, d_S, d_N and CND normals")
