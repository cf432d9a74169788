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
Point counts: n = K // 4; the local encoder keeps the nearest 2n, n, n, n // 2, n // 2 points, the decoder
n // 2, M, M with M = n // 4 (43 at K = 700); the global encoder does the same with R // 4 and is max-pooled.
"""
from __future__ import annotations

from typing import NamedTuple

import torch
from torch import nn
from torch.nn import functional as F

from stages.model.config import DENSE_LAYERS, NetworkConfig
from stages.model.qstn import QSTN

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
        e, d, a = config.encoder_width, config.decoder_width, config.attention_width
        self.join = _unit(2 * e if config.global_branch else e, d)
        self.piles = nn.ModuleList(_PileConv(d, d) for _ in range(3))
        self.refine = _unit(d, d)
        self.weight_head = nn.Conv1d(d, 1, 1)
        self.weighted = _unit(d, d)
        self.query = nn.Conv1d(d, a, 1)
        self.value = nn.Conv1d(d, a, 1)
        # SHS has no activation between these two layers (docs/method.md §3.1); 3 outputs, no sign logit (§9.13).
        self.normal_head = nn.Sequential(nn.Linear(a, a), nn.Linear(a, 3))
        self.neighbour_head = nn.Linear(d, 3)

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
        normal, weights, neighbour_normals = self._predict(patch, global_sample)
        return NetworkOutput(normal, rotation, weights, neighbour_normals)

    def _predict(self, patch: torch.Tensor, global_sample: torch.Tensor | None):
        """Backbone on inputs already in the QSTN frame -> (normal (B, 3), weights (B, M), normals (B, M, 3))."""
        config = self.config
        kept, m = config.patch_points // 4 // 2, config.neighbours
        idx = _knn(patch, config.encode_knn) if config.encode_knn > 1 else None
        local, distance_weights = self.local_encoder(patch, idx)
        if self.global_encoder is not None:
            code = self.global_encoder(global_sample, None)[0].amax(dim=2, keepdim=True)
            local = torch.cat([local, code.expand(-1, -1, kept)], dim=1)
        y0 = self.join(local)
        y1 = self.piles[0](y0, kept, distance_weights)
        y2 = self.piles[1](y1, m, distance_weights) + y1[:, :, :m] + y0[:, :, :m]
        feat = self.refine(self.piles[2](y2, m, distance_weights))
        weights = 0.01 + torch.sigmoid(self.weight_head(feat))
        weighted = self.weighted(feat * weights)
        # Softmax over the M points per channel, then the strongest channel's weight per point (SHS attention).
        attention = torch.softmax(self.query(weighted), dim=2).amax(dim=1, keepdim=True)
        normal = F.normalize(self.normal_head((self.value(weighted) * attention).sum(dim=2)), dim=1)
        neighbour_normals = F.normalize(self.neighbour_head(feat.transpose(1, 2)), dim=2)
        return normal, weights.squeeze(1), neighbour_normals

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


def _knn(points: torch.Tensor, k: int) -> torch.Tensor:
    """(B, N, k) int64 ids of each point's k nearest other points in its own cloud (B, N, 3), any order.

    The point itself is masked rather than dropped as the first hit, so a duplicate point is a neighbour
    (SHS drops whichever point comes first at distance 0).
    """
    with torch.no_grad():
        distances = torch.cdist(points, points)
        distances.diagonal(dim1=1, dim2=2).fill_(float("inf"))
        return distances.topk(k, dim=2, largest=False).indices


def _gather(x: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """x (B, C, N) at neighbour ids idx (B, N, K) -> (B, C, N, K); idx[b, i, j] = l means column l of x[b]."""
    (b, c, n), k = x.shape, idx.shape[2]
    return x.gather(2, idx.reshape(b, 1, n * k).expand(b, c, n * k)).view(b, c, n, k)


def _unit(c_in: int, c_out: int, *, norm: bool = True, relu: bool = True) -> nn.Sequential:
    """1x1 conv over (B, C, N), then BatchNorm and ReLU unless switched off: docs/method.md's "Conv1D"."""
    layers: list[nn.Module] = [nn.Conv1d(c_in, c_out, 1)]
    if norm:
        layers.append(nn.BatchNorm1d(c_out))
    if relu:
        layers.append(nn.ReLU())
    return nn.Sequential(*layers)


class _GraphConv(nn.Module):
    """Dense 1x1 layers over kNN edge features, max over the K neighbours: (B, C, N) -> (B, C + 3 growth, N).

    relative: edges are [neighbour pos - pos, neighbour feat - feat] (EncodeNet block 1), else
    [feat, neighbour feat, neighbour feat - feat]. With knn = 1 the layers run per point.
    """

    def __init__(self, channels: int, growth: int, knn: int, relative: bool):
        super().__init__()
        self.relative = relative
        first_in = channels if knn == 1 else channels + 3 if relative else 3 * channels
        self.first = _unit(first_in, growth)
        self.dense = nn.ModuleList(_unit(channels + i * growth, growth) for i in range(1, DENSE_LAYERS))
        out = channels + DENSE_LAYERS * growth
        self.out = _unit(out, out, norm=False, relu=False)

    def forward(self, x: torch.Tensor, pos: torch.Tensor, idx: torch.Tensor | None) -> torch.Tensor:
        if idx is None:
            edges = centre = x
        else:
            neighbours = _gather(x, idx)
            centre = x.unsqueeze(3).expand_as(neighbours)
            if self.relative:
                edges = torch.cat([_gather(pos, idx) - pos.unsqueeze(3), neighbours - centre], dim=1)
            else:
                edges = torch.cat([centre, neighbours, neighbours - centre], dim=1)
            edges, centre = edges.flatten(2), centre.flatten(2)
        y = torch.cat([self.first(edges), centre], dim=1)
        for layer in self.dense:
            y = torch.cat([layer(y), y], dim=1)
        y = self.out(y)
        return y if idx is None else y.view(len(x), -1, x.shape[2], idx.shape[2]).amax(dim=3)


class _EncodeNet(nn.Module):
    """Two blocks of (Conv1D to conv_channels, GraphConv): pos (B, 3, N) -> code (B, code_channels, N)."""

    def __init__(self, config: NetworkConfig, knn: int):
        super().__init__()
        c = config.conv_channels
        self.trans = nn.ModuleList([_unit(3, c), _unit(config.code_channels, c)])
        self.convs = nn.ModuleList([_GraphConv(c, config.growth_rate, knn, relative=True),
                                    _GraphConv(c, config.growth_rate, knn, relative=False)])

    def forward(self, pos: torch.Tensor, idx: torch.Tensor | None) -> torch.Tensor:
        x = pos
        for trans, conv in zip(self.trans, self.convs, strict=True):
            x = conv(trans(x), pos, idx)
        return x


class _FusionNet(nn.Module):
    """Position embedding and an MLP with one skip: pos (B, 3, N), code (B, C, N) -> (B, fusion_out, N)."""

    def __init__(self, config: NetworkConfig):
        super().__init__()
        p, c, w = config.position_width, config.code_channels, config.fusion_width
        self.embed = nn.Sequential(nn.Conv1d(3, p, 1), nn.ReLU(), nn.Conv1d(p, p, 1))
        # The third layer is as narrow as the skip needs: its output plus [embedding, code] is w channels again.
        self.before = nn.Sequential(_unit(p + c, w, norm=False), _unit(w, w, norm=False),
                                    _unit(w, w - p - c, norm=False))
        self.after = nn.Sequential(_unit(w, w, norm=False), _unit(w, config.fusion_out, norm=False, relu=False))

    def forward(self, pos: torch.Tensor, code: torch.Tensor) -> torch.Tensor:
        embedding = self.embed(pos)
        x = self.before(torch.cat([embedding, code], dim=1))
        return self.after(torch.cat([x, embedding, code], dim=1))


class _PileConv(nn.Module):
    """Point-reducing conv: (B, C_in, N) -> (B, C_out, keep), the first (nearest) ``keep`` points' features
    joined with a max-pooled summary of all N points, their features scaled by the distance weights first."""

    def __init__(self, c_in: int, c_out: int):
        super().__init__()
        self.spread = _unit(c_in, 2 * c_in)
        self.summary = _unit(2 * c_in, c_in // 2)
        self.out = _unit(c_in + c_in // 2, c_out)

    def forward(self, x: torch.Tensor, keep: int, weights: torch.Tensor) -> torch.Tensor:
        pooled = self.spread(x * weights[:, :, : x.shape[2]]).amax(dim=2, keepdim=True)
        summary = self.summary(pooled).expand(-1, -1, keep)
        return self.out(torch.cat([x[:, :, :keep], summary], dim=1))


class _PointEncoder(nn.Module):
    """EncodeNet + FusionNet + distance-weighted PileConvs: points (B, N, 3), kNN ids (B, N, knn) or None ->
    (features (B, encoder_width, n // 2), distance weights (B, 1, n // 2)) with n = N // 4."""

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

    def forward(self, points: torch.Tensor, idx: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor]:
        pos = points.transpose(1, 2)
        code = self.encode(pos, idx)
        y = self.lift(torch.cat([code, self.fusion(pos, code)], dim=1))
        weights = self._distance_weights(pos)
        n, piles = self.n, self.piles
        y1 = piles[0](y, 2 * n, weights)
        y2 = piles[1](y1, n, weights) + y1[:, :, :n]
        y3 = piles[2](y2, n, weights)
        y4 = piles[3](y3, n // 2, weights) + y3[:, :, : n // 2]
        y5 = piles[4](y4, n // 2, weights)
        return self.head(y5), weights[:, :, : n // 2]

    def _distance_weights(self, pos: torch.Tensor) -> torch.Tensor:
        """(B, 1, N) sigmoid(-alpha |p| + beta), rescaled to mean 1 over the N points (FKAConv/POCO style)."""
        distance = pos.detach().norm(dim=1)
        weights = torch.sigmoid(-self.alpha * distance + self.beta)
        total = weights.sum(dim=1, keepdim=True)
        # An all-zero row (sigmoid underflow) would divide by zero; SHS adds 1 there and 1e-6 everywhere.
        total = total + (total == 0) + 1e-6
        return (weights / total * distance.shape[1]).unsqueeze(1)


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
