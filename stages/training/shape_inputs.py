"""One shape's patch inputs (``ShapeArrays``, stages/ops/patches.py) from its cached stores: the one place that says
which store each input comes from, for the stages that train on patches and predict from them (``train``,
``predict``, ``pretrained``), so a new per-point input is added here.

- points: ``source``; normals (the targets): the source's GT normals, or ``twin_match``'s CND-corrected ones;
- ids: ``queries``; knn: the first K of ``knn``'s neighbours (rows sorted by distance, so a prefix is the K nearest);
- kth, frames: ``pca_frames``, made at K (the plan derives pca_frames.k from the network's profile), or computed here
  from those K neighbours (a shipped network, whose K the dataset's pca_frames need not share); a patch that reaches
  farther than its K nearest (``reach`` > 1) takes the ranks ``patch_ranks`` names, and its radius and frame are
  computed from them;
- global_idx, dmax: the first R ids of ``global_sampling``'s draws, all draws or the first ``draws`` (the draw order
  is sequential, so a prefix is itself a weighted draw without replacement).
"""
from __future__ import annotations

from collections.abc import Callable
from typing import Any, Literal

import numpy as np

from stages.ops.patches import ShapeArrays, patch_ranks
from stages.ops.pca import patch_radius, pca_frames


def shape_arrays(load: Callable[[str], Any], k: int, r: int, *, draws: int | None = None,
                 frames: Literal["cached", "computed"] = "cached",
                 targets: Literal["gt", "cnd"] = "gt", reach: int = 1,
                 scale: Literal["spread", "nearest"] = "spread") -> ShapeArrays:
    """The ``ShapeArrays`` of the shape whose stores ``load(stage name)`` returns (mappings name -> array): K = ``k``
    neighbours a patch, R = ``r`` ids a global sample, of every draw or the first ``draws``; ``frames``: the cached
    ``pca_frames`` or PCA frames computed here at K; ``targets``: GT normals or the CND-corrected ones; ``reach``: the
    patch spans the reach x K nearest (``patch_ranks``); ``scale``: with reach > 1, the radius and frame of the K
    points it takes (``spread``, computed here whatever ``frames`` says) or of the K nearest (``nearest``, as
    ``frames`` says)."""
    source, sample = load("source"), load("global_sampling")
    points = source["points"]
    normals = load("twin_match")["cnd_normals"] if targets == "cnd" else source["normals"]
    neighbours = load("knn")["idx"]
    if neighbours.shape[1] < reach * k:
        # the plan derives knn.k >= reach x K for every reader, so only stores of another plan get here
        raise ValueError(f"the patches reach {reach} x {k} = {reach * k} neighbours, but the knn store holds "
                         f"{neighbours.shape[1]}: give -p knn.k={reach * k} or more")
    knn = neighbours[:, :k] if reach == 1 else np.ascontiguousarray(neighbours[:, patch_ranks(k, reach)])
    if reach > 1 and scale == "spread":
        kth = patch_radius(points, knn)
        patch_frames = pca_frames(points, knn, kth)
    elif frames == "cached":
        cached = load("pca_frames")
        kth, patch_frames = cached["radius"], cached["frames"]
    else:
        nearest = np.ascontiguousarray(neighbours[:, :k])
        kth = patch_radius(points, nearest)
        patch_frames = pca_frames(points, nearest, kth)
    return ShapeArrays(points, normals, load("queries")["ids"], knn, kth, patch_frames,
                       np.ascontiguousarray(sample["idx"][:draws, :, :r]), sample["dmax"])
