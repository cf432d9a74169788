"""The two-branch SHS-style normal network with a shared QSTN (docs/method.md §3.1, §3.2, §9.9, §9.13).

In:  patch (B, K, 3) float32, the query's K nearest neighbours sorted by distance (row 0 the query, at the
       origin), scaled into the unit ball and PCA-aligned, p' = p @ U (docs/method.md §2.3, §2.5);
     global_sample (B, R, 3) float32, the distance-weighted global draw, centred on the query, in the unit ball,
       turned by the same U (docs/method.md §2.4, §2.5); a single-branch network takes None.
Out: ``NetworkOutput``:
     normal (B, 3) float32, unit query normals in the QSTN frame;
     rotation (B, 3, 3) float32, the QSTN rotation R, p'' = p' @ R (the identity when the QSTN is off);
     weights (B, M) float32 in (0.01, 1.01), one per patch row 0..M-1 (the M nearest points, query included);
     neighbour_normals (B, M, 3) float32, unit normals of patch rows 0..M-1, in the QSTN frame.
Frames: R is computed from the PCA-frame patch alone and turns both inputs (docs/method.md §9.9), so the backbone and
its outputs live in the QSTN frame. To the PCA frame: n' = n'' @ R.T (``to_pca_frame``, what the losses compare);
to the world: n = n'' @ R.T @ U.T (``to_world``). Normals are unoriented; SHS's sign logit is omitted (§9.13).
With ``frame_prior``, both heads' outputs are corrections added to the frame's normal, e3 @ R in the QSTN frame,
before they are normalised.
Point counts: n = K // 4; the local encoder keeps the nearest 2n, n, n, n // 2, n // 2 points, the decoder
n // 2, M, M with M = n // 4 (43 at K = 700); the global encoder does the same with R // 4 and is max-pooled.
With ``fine_points`` F set, a third encoder does the same on the patch's first F rows rescaled to their own unit
ball (``_fine_patch``), max-pooled like the global one; the join takes both codes after the local features.
Layout: features are channels-last, (B, N, C), or (B, N, K, C) on kNN edges, and every 1x1 conv is ``F.linear``
(stages/model/qstn.py ``folded_weights``); the modules, so the state_dict, are those of the channels-first SHS
layers. A conv over channels that are constant along the points (a pooled summary, a point's own features on its K
edges) is split: its columns for those channels run once per point, not once per edge or per kept point.
"""
from __future__ import annotations

from typing import NamedTuple

import torch
from torch import nn
from torch.nn import functional as F

from stages.model.config import DENSE_LAYERS, NetworkConfig
from stages.model.qstn import QSTN, folded_weights, norm_relu


class NetworkOutput(NamedTuple):
    """normal (B, 3) and neighbour_normals (B, M, 3), unit, QSTN frame; rotation (B, 3, 3), p'' = p' @ rotation;
    weights (B, M) in (0.01, 1.01) for patch rows 0..M-1. See the module docstring for the frames."""

    normal: torch.Tensor
    rotation: torch.Tensor
    weights: torch.Tensor
    neighbour_normals: torch.Tensor


class Network(nn.Module):
    """Local patch encoder + global sample encoder, hierarchical fusion, attention-weighted normal head,
    point-weight head and neighbour-normal head, behind a shared QSTN (docs/method.md §3.1, §3.2).

    BatchNorm over pooled features needs B >= 2 patches in training mode; eval mode takes any B >= 1.
    """

    def __init__(self, config: NetworkConfig = NetworkConfig()):
        super().__init__()
        if not isinstance(config, NetworkConfig):
            raise ValueError(f"config must be a NetworkConfig; got {type(config).__name__}")
        self.config = config
        self.qstn = QSTN(config.qstn_widths) if config.qstn else None
        self.local_encoder = _PointEncoder(config, config.encode_knn, config.patch_points)
        self.global_encoder = _PointEncoder(config, 1, config.global_points) if config.global_branch else None
        fine = config.fine_points
        self.fine_encoder = None if fine is None else _PointEncoder(config, config.encode_knn, fine)
        e, d, a = config.encoder_width, config.decoder_width, config.attention_width
        self.join = _unit(e * (1 + config.global_branch + (fine is not None)), d)
        self.piles = nn.ModuleList(_PileConv(d, d) for _ in range(3))
        self.refine = _unit(d, d)
        self.weight_head = nn.Conv1d(d, 1, 1)
        self.weighted = _unit(d, d)
        self.query = nn.Conv1d(d, a, 1)
        self.value = nn.Conv1d(d, a, 1)
        # SHS has no activation between these two layers (docs/method.md §3.1); 3 outputs, no sign logit (§9.13).
        self.normal_head = nn.Sequential(nn.Linear(a, a), nn.Linear(a, 3))
        self.neighbour_head = nn.Linear(d, 3)
        if config.frame_prior:
            # after the default init, so that every other weight starts as it would without the prior
            for last in (self.normal_head[-1], self.neighbour_head):
                nn.init.zeros_(last.weight)
                nn.init.zeros_(last.bias)

    def forward(self, patch: torch.Tensor, global_sample: torch.Tensor | None = None) -> NetworkOutput:
        """patch (B, K, 3), global_sample (B, R, 3) or None without the global branch, both PCA frame, the
        parameters' dtype -> NetworkOutput (module docstring). ValueError on a wrong shape, dtype or B."""
        self._check_inputs(patch, global_sample)
        if self.qstn is None:
            rotation = torch.eye(3, dtype=patch.dtype, device=patch.device).expand(len(patch), 3, 3)
        else:
            rotation = self.qstn(patch).rotation
            patch = patch @ rotation
            if global_sample is not None:
                global_sample = global_sample @ rotation
        # the frame's normal, e3 in the PCA frame, in the QSTN frame: e3 @ R, R's last row
        prior = rotation[:, 2] if self.config.frame_prior else None
        normal, weights, neighbour_normals = self._predict(patch, global_sample, prior)
        return NetworkOutput(normal, rotation, weights, neighbour_normals)

    def _predict(self, patch: torch.Tensor, global_sample: torch.Tensor | None, prior: torch.Tensor | None = None):
        """Backbone on inputs already in the QSTN frame -> (normal (B, 3), weights (B, M), normals (B, M, 3)); with a
        prior (B, 3), the heads' outputs are corrections added to it before normalising."""
        config = self.config
        kept, m = config.patch_points // 4 // 2, config.neighbours
        rows = _knn(patch, config.encode_knn) if config.encode_knn > 1 else None
        local, distance_weights = self.local_encoder(patch, rows)
        codes = []
        if self.global_encoder is not None:
            codes.append(self.global_encoder(global_sample, None)[0].amax(dim=1, keepdim=True))
        if self.fine_encoder is not None:
            fine = _fine_patch(patch, config.fine_points)
            codes.append(self.fine_encoder(fine, _knn(fine, config.encode_knn))[0].amax(dim=1, keepdim=True))
        y0 = _run(self.join, local, torch.cat(codes, dim=2) if codes else None)
        y1 = self.piles[0](y0, kept, distance_weights)
        y2 = self.piles[1](y1, m, distance_weights) + y1[:, :m] + y0[:, :m]
        feat = _run(self.refine, self.piles[2](y2, m, distance_weights))
        weights = 0.01 + torch.sigmoid(_run(self.weight_head, feat))
        weighted = _run(self.weighted, feat * weights)
        # Softmax over the M points per channel, then the strongest channel's weight per point (SHS attention).
        attention = torch.softmax(_run(self.query, weighted), dim=1).amax(dim=2, keepdim=True)
        normal = self.normal_head((_run(self.value, weighted) * attention).sum(dim=1))
        neighbour_normals = self.neighbour_head(feat)
        if prior is not None:
            normal, neighbour_normals = normal + prior, neighbour_normals + prior.unsqueeze(1)
        return F.normalize(normal, dim=1), weights.squeeze(2), F.normalize(neighbour_normals, dim=2)

    def _check_inputs(self, patch: torch.Tensor, global_sample: torch.Tensor | None) -> None:
        config, dtype = self.config, self.join[0].weight.dtype
        _check_cloud(patch, "patch", config.patch_points, dtype)
        if self.training and len(patch) < 2:
            raise ValueError(f"patch must hold B >= 2 patches in training mode (BatchNorm); got B = {len(patch)}")
        if self.global_encoder is None:
            if global_sample is not None:
                raise ValueError("global_sample must be None for a network without the global branch")
            return
        if global_sample is None:
            raise ValueError(f"global_sample must be a tensor (B, {config.global_points}, 3); got None")
        _check_cloud(global_sample, "global_sample", config.global_points, dtype)
        if len(global_sample) != len(patch):
            raise ValueError(f"global_sample must hold B = {len(patch)} samples like patch; got {len(global_sample)}")


def to_pca_frame(vectors: torch.Tensor, rotation: torch.Tensor) -> torch.Tensor:
    """vectors (B, 3) or (B, M, 3) in the QSTN frame -> the same shape in the PCA frame: v @ rotation.T.

    rotation: (B, 3, 3), ``NetworkOutput.rotation``. ValueError on shapes that do not fit.
    """
    _check_vectors(vectors, "vectors")
    _check_frames(rotation, "rotation", len(vectors))
    return _untransform(vectors, rotation.to(vectors.dtype))


def to_world(vectors: torch.Tensor, rotation: torch.Tensor, frames: torch.Tensor) -> torch.Tensor:
    """vectors (B, 3) or (B, M, 3) in the QSTN frame -> the same shape in the world: v @ rotation.T @ frames.T.

    rotation: (B, 3, 3), ``NetworkOutput.rotation``. frames: (B, 3, 3), the patches' PCA frames U (p' = p @ U,
    det may be -1; docs/method.md §2.5). ValueError on shapes that do not fit.
    """
    _check_vectors(vectors, "vectors")
    _check_frames(rotation, "rotation", len(vectors))
    _check_frames(frames, "frames", len(vectors))
    return _untransform(_untransform(vectors, rotation.to(vectors.dtype)), frames.to(vectors.dtype))


def _untransform(vectors: torch.Tensor, matrices: torch.Tensor) -> torch.Tensor:
    """Row vectors times each batch item's matrix transposed: out[b, ..., i] = sum_j v[b, ..., j] A[b, i, j]."""
    return torch.einsum("b...j,bij->b...i", vectors, matrices)


def _fine_patch(patch: torch.Tensor, points: int) -> torch.Tensor:
    """patch (B, K, 3), rows sorted by distance from the query at the origin -> (B, points, 3): its first ``points``
    rows divided by the largest of their norms, so that they fill their own unit ball (rows all at the query stay
    zeros). Rotations keep norms, so this commutes with the QSTN's turn."""
    fine = patch[:, :points]
    radius = fine.detach().norm(dim=2).amax(dim=1)
    return fine / torch.where(radius > 0, radius, torch.ones_like(radius)).view(-1, 1, 1)


def _knn(points: torch.Tensor, k: int) -> torch.Tensor:
    """(B, N, k) int64 rows of each point's k nearest other points in its own cloud (B, N, 3), any order, as
    rows of the flattened batch (B * N, ...): row b * N + l is point l of cloud b.

    The point itself is masked rather than dropped as the first hit, so a duplicate point is a neighbour
    (SHS drops whichever point comes first at distance 0).
    """
    with torch.no_grad():
        distances = torch.cdist(points, points)
        distances.diagonal(dim1=1, dim2=2).fill_(float("inf"))
        ids = distances.topk(k, dim=2, largest=False).indices
        b, n = points.shape[:2]
        return ids + torch.arange(0, b * n, n, device=points.device).view(b, 1, 1)


def _gather(x: torch.Tensor, rows: torch.Tensor) -> torch.Tensor:
    """x (B, N, C) at neighbour rows (B, N, K) of the flattened batch (``_knn``) -> (B, N, K, C)."""
    return x.reshape(-1, x.shape[2]).index_select(0, rows.view(-1)).view(*rows.shape, x.shape[2])


def _run(unit: nn.Module, x: torch.Tensor, tail: torch.Tensor | None = None) -> torch.Tensor:
    """A ``_unit`` (or a bare Conv1d) on channels-last x (..., C_x) -> (..., C_out).

    tail (..., C_t), broadcastable to x's leading shape (one row per cloud or per point, say), stands for channels
    joined after x's: the conv's columns for them run on tail's rows alone and are added before BatchNorm.
    """
    conv, *rest = unit if isinstance(unit, nn.Sequential) else (unit,)
    norm = rest[0] if rest and isinstance(rest[0], nn.BatchNorm1d) else None
    weight, bias = folded_weights(conv, norm)
    if tail is None:
        y = F.linear(x, weight, bias)
    else:
        c = x.shape[-1]
        y = F.linear(x, weight[:, :c]) + F.linear(tail, weight[:, c:], bias)
    return norm_relu(y, norm, relu=bool(rest) and isinstance(rest[-1], nn.ReLU))


def _chain(units: nn.Sequential, x: torch.Tensor) -> torch.Tensor:
    """``_run`` of each unit in turn on channels-last x (..., C)."""
    for unit in units:
        x = _run(unit, x)
    return x


def _unit(c_in: int, c_out: int, *, norm: bool = True, relu: bool = True) -> nn.Sequential:
    """1x1 conv over (B, C, N), then BatchNorm and ReLU unless switched off: docs/method.md's "Conv1D"; run on
    channels-last data by ``_run``."""
    layers: list[nn.Module] = [nn.Conv1d(c_in, c_out, 1)]
    if norm:
        layers.append(nn.BatchNorm1d(c_out))
    if relu:
        layers.append(nn.ReLU())
    return nn.Sequential(*layers)


class _GraphConv(nn.Module):
    """Dense 1x1 layers over kNN edge features, max over the K neighbours: (B, N, C) -> (B, N, C + 3 growth).

    relative: edges are [neighbour pos - pos, neighbour feat - feat] (EncodeNet block 1), else
    [feat, neighbour feat, neighbour feat - feat]. With knn = 1 the layers run per point.
    Every layer's input ends with the point's own features, the same on its K edges, so their columns run per
    point; the first layer is linear in [pos, feat] of the two ends, so it too runs per point and is gathered.
    """

    def __init__(self, channels: int, growth: int, knn: int, relative: bool):
        super().__init__()
        self.relative = relative
        first_in = channels if knn == 1 else channels + 3 if relative else 3 * channels
        self.first = _unit(first_in, growth)
        self.dense = nn.ModuleList(_unit(channels + i * growth, growth) for i in range(1, DENSE_LAYERS))
        out = channels + DENSE_LAYERS * growth
        self.out = _unit(out, out, norm=False, relu=False)

    def forward(self, x: torch.Tensor, pos: torch.Tensor, rows: torch.Tensor | None) -> torch.Tensor:
        """x (B, N, C), pos (B, N, 3), rows (B, N, K) from ``_knn`` or None -> (B, N, C + 3 growth)."""
        if rows is None:
            centre, grown = x, _run(self.first, x)
        else:
            centre, grown = x.unsqueeze(2), self._first_on_edges(x, pos, rows)
        # grown (..., i growth): the dense layers' outputs so far on each edge, newest first, as SHS joins them.
        for layer in self.dense:
            grown = torch.cat([_run(layer, grown, centre), grown], dim=-1)
        weight, bias = folded_weights(self.out[0])
        g = grown.shape[-1]
        y = F.linear(grown, weight[:, :g])
        # No BatchNorm or ReLU in self.out, so the per-point part can join after the max over the K edges.
        return (y if rows is None else y.amax(dim=2)) + F.linear(x, weight[:, g:], bias)

    def _first_on_edges(self, x: torch.Tensor, pos: torch.Tensor, rows: torch.Tensor) -> torch.Tensor:
        """The first unit on the K edges of each point -> (B, N, K, growth): W [p_j - p_i, f_j - f_i] + b is
        z_j - z_i + b with z = W [p, f], and W [f_i, f_j, f_j - f_i] + b is (W_1 - W_3) f_i + b + (W_2 + W_3) f_j."""
        norm = self.first[1]
        weight, bias = folded_weights(self.first[0], norm)
        if self.relative:
            z = F.linear(torch.cat([pos, x], dim=2), weight)
            y = _gather(z, rows) - (z - bias).unsqueeze(2)
        else:
            own, other, difference = weight.split(x.shape[2], dim=1)
            y = _gather(F.linear(x, other + difference), rows) + F.linear(x, own - difference, bias).unsqueeze(2)
        return norm_relu(y, norm, relu=True)


class _EncodeNet(nn.Module):
    """Two blocks of (Conv1D to conv_channels, GraphConv): pos (B, N, 3), kNN rows (B, N, K) from ``_knn`` or None
    -> code (B, N, code_channels)."""

    def __init__(self, config: NetworkConfig, knn: int):
        super().__init__()
        c = config.conv_channels
        self.trans = nn.ModuleList([_unit(3, c), _unit(config.code_channels, c)])
        self.convs = nn.ModuleList([_GraphConv(c, config.growth_rate, knn, relative=True),
                                    _GraphConv(c, config.growth_rate, knn, relative=False)])

    def forward(self, pos: torch.Tensor, rows: torch.Tensor | None) -> torch.Tensor:
        x = pos
        for trans, conv in zip(self.trans, self.convs, strict=True):
            x = conv(_run(trans, x), pos, rows)
        return x


class _FusionNet(nn.Module):
    """Position embedding and an MLP with one skip: pos (B, N, 3), code (B, N, C) -> (B, N, fusion_out)."""

    def __init__(self, config: NetworkConfig):
        super().__init__()
        p, c, w = config.position_width, config.code_channels, config.fusion_width
        self.embed = nn.Sequential(nn.Conv1d(3, p, 1), nn.ReLU(), nn.Conv1d(p, p, 1))
        # The third layer is as narrow as the skip needs: its output plus [embedding, code] is w channels again.
        self.before = nn.Sequential(_unit(p + c, w, norm=False), _unit(w, w, norm=False),
                                    _unit(w, w - p - c, norm=False))
        self.after = nn.Sequential(_unit(w, w, norm=False), _unit(w, config.fusion_out, norm=False, relu=False))

    def forward(self, pos: torch.Tensor, code: torch.Tensor) -> torch.Tensor:
        embedding = _run(self.embed[2], torch.relu_(_run(self.embed[0], pos)))
        x = _chain(self.before, torch.cat([embedding, code], dim=2))
        return _chain(self.after, torch.cat([x, embedding, code], dim=2))


class _PileConv(nn.Module):
    """Point-reducing conv: (B, N, C_in), distance weights (B, >= N, 1) -> (B, keep, C_out), the first (nearest)
    ``keep`` points' features joined with a max-pooled summary of all N points, their features scaled by the
    distance weights first."""

    def __init__(self, c_in: int, c_out: int):
        super().__init__()
        self.spread = _unit(c_in, 2 * c_in)
        self.summary = _unit(2 * c_in, c_in // 2)
        self.out = _unit(c_in + c_in // 2, c_out)

    def forward(self, x: torch.Tensor, keep: int, weights: torch.Tensor) -> torch.Tensor:
        pooled = _run(self.spread, x * weights[:, : x.shape[1]]).amax(dim=1, keepdim=True)
        return _run(self.out, x[:, :keep], _run(self.summary, pooled))


class _PointEncoder(nn.Module):
    """EncodeNet + FusionNet + distance-weighted PileConvs: points (B, N, 3), kNN rows (B, N, knn) from ``_knn``
    or None -> (features (B, n // 2, encoder_width), distance weights (B, n // 2, 1)) with n = N // 4."""

    def __init__(self, config: NetworkConfig, knn: int, points: int):
        super().__init__()
        self.n = points // 4
        w = config.encoder_width
        self.encode = _EncodeNet(config, knn)
        self.fusion = _FusionNet(config)
        self.lift = _unit(config.code_channels + config.fusion_out, w)
        self.piles = nn.ModuleList([_PileConv(w, 2 * w)] + [_PileConv(2 * w, 2 * w) for _ in range(4)])
        self.head = nn.Sequential(_unit(2 * w, 2 * w), _unit(2 * w, w))
        self.alpha = nn.Parameter(torch.ones(1))
        self.beta = nn.Parameter(torch.ones(1))

    def forward(self, points: torch.Tensor, rows: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor]:
        code = self.encode(points, rows)
        y = _run(self.lift, torch.cat([code, self.fusion(points, code)], dim=2))
        weights = self._distance_weights(points)
        n, piles = self.n, self.piles
        y1 = piles[0](y, 2 * n, weights)
        y2 = piles[1](y1, n, weights) + y1[:, :n]
        y3 = piles[2](y2, n, weights)
        y4 = piles[3](y3, n // 2, weights) + y3[:, : n // 2]
        y5 = piles[4](y4, n // 2, weights)
        return _chain(self.head, y5), weights[:, : n // 2]

    def _distance_weights(self, points: torch.Tensor) -> torch.Tensor:
        """(B, N, 1) sigmoid(-alpha |p| + beta), rescaled to mean 1 over the N points (FKAConv/POCO style)."""
        distance = points.detach().norm(dim=2)
        weights = torch.sigmoid(-self.alpha * distance + self.beta)
        total = weights.sum(dim=1, keepdim=True)
        # An all-zero row (sigmoid underflow) would divide by zero; SHS adds 1 there and 1e-6 everywhere.
        total = total + (total == 0) + 1e-6
        return (weights / total * distance.shape[1]).unsqueeze(2)


def _check_cloud(points: torch.Tensor, name: str, count: int, dtype: torch.dtype) -> None:
    if not isinstance(points, torch.Tensor) or points.ndim != 3 or points.shape[1:] != (count, 3) \
            or points.dtype != dtype or len(points) < 1:
        raise ValueError(f"{name} must be a {dtype} tensor (B, {count}, 3) with B >= 1; got {_describe(points)}")


def _check_vectors(vectors: torch.Tensor, name: str) -> None:
    if not isinstance(vectors, torch.Tensor) or vectors.ndim not in (2, 3) or vectors.shape[-1] != 3 \
            or not vectors.is_floating_point():
        raise ValueError(f"{name} must be a float tensor (B, 3) or (B, M, 3); got {_describe(vectors)}")


def _check_frames(matrices: torch.Tensor, name: str, batch: int) -> None:
    if not isinstance(matrices, torch.Tensor) or matrices.shape != (batch, 3, 3) or not matrices.is_floating_point():
        raise ValueError(f"{name} must be a float tensor ({batch}, 3, 3); got {_describe(matrices)}")


def _describe(value: object) -> str:
    """A tensor's dtype and shape, or another object's type, for error messages."""
    return f"{value.dtype} {tuple(value.shape)}" if isinstance(value, torch.Tensor) else type(value).__name__
