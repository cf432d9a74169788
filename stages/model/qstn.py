"""Quaternion spatial transformer (PCPNet QSTN, docs/method.md §3.2) and the quaternion-to-rotation map.

In:  patch (B, K, 3) float32, PCA-aligned local patches (docs/method.md §2.5) with the query at the origin;
     q (B, 4) float, quaternions (a, b, c, d) = (w, x, y, z), scalar first, any non-zero norm.
Out: ``QSTN(...)(patch)`` -> ``QSTNOutput(rotation (B, 3, 3), quaternion (B, 4))``, the quaternion unit-norm;
     ``quat_to_rotmat(q)`` -> (B, 3, 3) rotation matrices with det +1.

Convention (PCPNet ``batch_quat_to_rotmat``): with s = 2 / |q|^2,
    R = [[1 - s(c² + d²), s(bc - ad),     s(bd + ac)    ],
         [s(bc + ad),     1 - s(b² + d²), s(cd - ab)    ],
         [s(bd - ac),     s(cd + ab),     1 - s(b² + c²)]],
the usual column-vector matrix of q, so q = (cos θ/2, 0, 0, sin θ/2) gives a rotation by +θ about z.
The network applies it to row vectors, p' = p @ R (PCPNet, docs/method.md §3.2), which turns points by the inverse
of q; p' @ R.T undoes it. Only this row-vector use matters downstream: ``R`` maps the PCA frame to the QSTN frame.

Layout: the 1x1 convs run on channels-last data (B, ..., C) as ``F.linear`` with the Conv1d weight (C_out, C_in, 1)
squeezed (``folded_weights``, ``norm_relu``, shared with stages/model/network.py): on the CPU that is faster than
oneDNN's conv on (B, C, N), and the modules, so the state_dict, stay those of a channels-first network.
"""
from __future__ import annotations

from typing import NamedTuple

import torch
from torch import nn
from torch.nn import functional as F

from stages.model.config import PAPER_WIDTHS


class QSTNOutput(NamedTuple):
    """rotation (B, 3, 3) float32, applied as p' = p @ rotation; quaternion (B, 4) float32, unit-norm, scalar first."""

    rotation: torch.Tensor
    quaternion: torch.Tensor


def quat_to_rotmat(q: torch.Tensor) -> torch.Tensor:
    """(B, 3, 3) rotation matrices of quaternions q (B, 4) = (w, x, y, z), scalar first, of any non-zero norm.

    Orthonormal with det +1 for every non-zero q; q and -q give the same matrix. See the module docstring for
    the convention. Raises ValueError when q is not a float (B, 4) tensor or a row has zero norm.
    """
    if not isinstance(q, torch.Tensor) or q.ndim != 2 or q.shape[1] != 4 or not q.is_floating_point():
        got = f"{q.dtype} {tuple(q.shape)}" if isinstance(q, torch.Tensor) else type(q).__name__
        raise ValueError(f"q must be a float tensor (B, 4); got {got}")
    zero = (q.detach() == 0).all(dim=1)
    if zero.any():
        raise ValueError(f"q must have non-zero rows; row {int(zero.nonzero()[0])} is all zeros")
    return _quat_to_rotmat(q)


def _quat_to_rotmat(q: torch.Tensor) -> torch.Tensor:
    s = 2.0 / (q * q).sum(dim=1)
    a, b, c, d = q.unbind(dim=1)
    rows = (
        (1 - s * (c * c + d * d), s * (b * c - a * d), s * (b * d + a * c)),
        (s * (b * c + a * d), 1 - s * (b * b + d * d), s * (c * d - a * b)),
        (s * (b * d - a * c), s * (c * d + a * b), 1 - s * (b * b + c * c)),
    )
    return torch.stack([torch.stack(row, dim=1) for row in rows], dim=1)


class QSTN(nn.Module):
    """PointNet on the local patch -> one rotation per patch (PCPNet QSTN).

    widths: (c1, c2, c3, f1, f2) positive ints, default ``PAPER_WIDTHS``: per-point 1x1 convs 3 -> c1 -> c2 -> c3
    (each BatchNorm + ReLU), max-pool over the K points, FC c3 -> f1 -> f2 (BatchNorm + ReLU) and f2 -> 4.
    The identity quaternion (1, 0, 0, 0) is added to the last layer's output, so an output of zero means no
    rotation, and that layer starts at zero, so an untrained QSTN is the identity; the sum is normalised to unit
    length and turned into R by ``quat_to_rotmat``.
    BatchNorm over the pooled features needs B >= 2 in training mode.
    """

    def __init__(self, widths: tuple[int, int, int, int, int] = PAPER_WIDTHS):
        super().__init__()
        if len(widths) != 5 or not all(isinstance(w, int) and not isinstance(w, bool) and w >= 1 for w in widths):
            raise ValueError(f"widths must be 5 positive ints (c1, c2, c3, f1, f2); got {widths!r}")
        c1, c2, c3, f1, f2 = widths
        self.points = nn.Sequential(
            *_layer(nn.Conv1d(3, c1, 1), nn.BatchNorm1d(c1)),
            *_layer(nn.Conv1d(c1, c2, 1), nn.BatchNorm1d(c2)),
            *_layer(nn.Conv1d(c2, c3, 1), nn.BatchNorm1d(c3)),
        )
        self.head = nn.Sequential(
            *_layer(nn.Linear(c3, f1), nn.BatchNorm1d(f1)),
            *_layer(nn.Linear(f1, f2), nn.BatchNorm1d(f2)),
            nn.Linear(f2, 4),
        )
        # The inputs are already PCA-aligned, so training starts from no rotation (the spatial-transformer
        # convention): PyTorch's default init of the last layer rotated the patches by about 70 degrees on average
        # at the start, undoing the alignment (docs/method.md §3.2).
        nn.init.zeros_(self.head[-1].weight)
        nn.init.zeros_(self.head[-1].bias)
        self.register_buffer("identity", torch.tensor([1.0, 0.0, 0.0, 0.0]), persistent=False)

    def forward(self, patch: torch.Tensor) -> QSTNOutput:
        """patch (B, K, 3) float -> QSTNOutput(rotation (B, 3, 3), quaternion (B, 4))."""
        if not isinstance(patch, torch.Tensor) or patch.ndim != 3 or patch.shape[2] != 3:
            got = f"{patch.dtype} {tuple(patch.shape)}" if isinstance(patch, torch.Tensor) else type(patch).__name__
            raise ValueError(f"patch must be a tensor (B, K, 3); got {got}")
        x = patch
        layers = iter(self.points)
        for conv, norm, _ in zip(layers, layers, layers, strict=True):
            x = norm_relu(F.linear(x, *folded_weights(conv, norm)), norm, relu=True)
        q = F.normalize(self.head(x.amax(dim=1)) + self.identity, dim=1)
        return QSTNOutput(_quat_to_rotmat(q), q)


def folded_weights(conv: nn.Conv1d, norm: nn.BatchNorm1d | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """A 1x1 Conv1d as ``F.linear`` weights for channels-last data: (weight (C_out, C_in), bias (C_out)).

    An eval-mode ``norm`` after it is folded in, BN(W x + b) = (s W) x + s (b - mean) + beta with
    s = gamma / sqrt(var + eps), recomputed on every call so that it follows the parameters; a training-mode
    ``norm`` is left to ``norm_relu``, as its statistics come from the batch.
    """
    weight, bias = conv.weight.squeeze(2), conv.bias
    if norm is not None and not norm.training:
        scale = norm.weight * torch.rsqrt(norm.running_var + norm.eps)
        weight = weight * scale[:, None]
        bias = (bias - norm.running_mean) * scale + norm.bias
    return weight, bias


def norm_relu(y: torch.Tensor, norm: nn.BatchNorm1d | None, relu: bool) -> torch.Tensor:
    """The rest of a conv unit on its linear output y (..., C): a training-mode ``norm`` over all the leading
    positions together (what BatchNorm1d does over (B, C, N)), then ReLU if ``relu``. Same shape as y."""
    if norm is not None and norm.training:
        y = norm(y.reshape(-1, y.shape[-1])).view(y.shape)
    # In place: neither addmm nor batch_norm keeps its output for the backward pass.
    return torch.relu_(y) if relu else y


def _layer(linear: nn.Module, norm: nn.Module) -> tuple[nn.Module, nn.Module, nn.Module]:
    return linear, norm, nn.ReLU()
