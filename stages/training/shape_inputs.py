"""One shape's patch inputs (``ShapeArrays``, stages/ops/patches.py) from its cached stores: the one place that says
which store each input comes from, for the stages that train on patches and predict from them (``train``,
``predict``, ``pretrained``), so a new per-point input is added here.

- points: ``source``; normals (the targets): the source's GT normals, or ``twin_match``'s CND-corrected ones;
- ids: ``queries``; knn: the first K of ``knn``'s neighbours (rows sorted by distance, so a prefix is the K nearest);
- kth, frames: ``pca_frames``, made at K (the plan derives pca_frames.k from the network's profile), or computed here
  from those K neighbours (a shipped network, whose K the dataset's pca_frames need not share); a patch that reaches
  farther than its K nearest (``reach`` > 1) takes the ranks ``patch_ranks`` names, and its radius and frame are
  computed from them; the ``residual`` frame rule computes each frame here, from K and from frame_k neighbours;
- global_idx, dmax: the first R ids of ``global_sampling``'s draws, all draws or the first ``draws`` (the draw order
  is sequential, so a prefix is itself a weighted draw without replacement).
"""
from __future__ import annotations

from collections.abc import Callable
from typing import Any, Literal

import numpy as np

from stages.model.config import BAND_WIDTH
from stages.ops.patches import ShapeArrays, patch_ranks
from stages.ops.pca import patch_radius, pca_frames, ruled_frames


def shape_arrays(load: Callable[[str], Any], k: int, r: int, *, draws: int | None = None,
                 frames: Literal["cached", "computed"] = "cached",
                 targets: Literal["gt", "cnd"] = "gt", reach: int = 1,
                 scale: Literal["spread", "nearest"] = "spread", frame_k: int | None = None,
                 frame_rule: Literal["wide", "residual", "band"] = "wide", band_k: int | None = None,
                 band_width: float = BAND_WIDTH) -> ShapeArrays:
    """The ``ShapeArrays`` of the shape whose stores ``load(stage name)`` returns (mappings name -> array): K = ``k``
    neighbours a patch, R = ``r`` ids a global sample, of every draw or the first ``draws``; ``frames``: the cached
    ``pca_frames`` or PCA frames computed here; ``targets``: GT normals or the CND-corrected ones; ``reach``: the
    patch spans the reach x K nearest (``patch_ranks``); ``scale``: with reach > 1, the radius and frame of the K
    points it takes (``spread``, computed here) or of the K nearest (``nearest``); ``frame_k``: the frame is PCA's
    over the frame_k nearest instead (cached at that k, or computed), the radius staying the patch's; ``frame_rule``
    ``residual``: that wide frame only where the plane fit's residual looks like noise, else the frame of the points
    the radius is taken from (``residual_frames``, computed here); ``band``: the frame of those of the frame_k nearest
    that lie within ``band_width`` deviations of the plane of the ``band_k`` nearest (None: the K nearest;
    ``band_frames``, computed here; needs reach 1)."""
    source, sample = load("source"), load("global_sampling")
    points = source["points"]
    normals = load("twin_match")["cnd_normals"] if targets == "cnd" else source["normals"]
    neighbours = load("knn")["idx"]
    widest = max(reach * k, frame_k or 0)
    if neighbours.shape[1] < widest:
        # the plan derives knn.k for every reader, so only stores of another plan get here
        raise ValueError(f"the patches read {widest} neighbours, but the knn store holds {neighbours.shape[1]}: "
                         f"give -p knn.k={widest} or more")
    knn = neighbours[:, :k] if reach == 1 else np.ascontiguousarray(neighbours[:, patch_ranks(k, reach)])
    spread = reach > 1 and scale == "spread"
    scaled_by = knn if spread else neighbours[:, :k]
    framed_by = scaled_by if frame_k is None else neighbours[:, :frame_k]
    if frame_rule in ("residual", "band"):
        kth = patch_radius(points, np.ascontiguousarray(scaled_by))
        patch_frames = ruled_frames(frame_rule, points, scaled_by, framed_by, width=band_width, band_k=band_k)
    elif frames == "cached" and not spread:
        cached = load("pca_frames")  # made at frame_k, or K
        patch_frames = cached["frames"]
        kth = cached["radius"] if frame_k is None else patch_radius(points, np.ascontiguousarray(scaled_by))
    else:
        kth = patch_radius(points, np.ascontiguousarray(scaled_by))
        framed = np.ascontiguousarray(framed_by)
        patch_frames = pca_frames(points, framed, kth if frame_k is None else patch_radius(points, framed))
    return ShapeArrays(points, normals, load("queries")["ids"], knn, kth, patch_frames,
                       np.ascontiguousarray(sample["idx"][:draws, :, :r]), sample["dmax"])
