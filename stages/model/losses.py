"""The seed's training losses L1-L5 (docs/method.md §3.3, §9.2-§9.5), per sample and confidence-weighted.

In:  outputs, a ``NetworkOutput``: normal (B, 3) and neighbour_normals (B, M, 3) in the QSTN frame,
       rotation (B, 3, 3) R (p'' = p' @ R), weights (B, M) for patch rows 0..M-1;
     targets, a ``LossTargets``: normal (B, 3) the GT query normal, patch_normals (B, K, 3) the GT normals of the
       patch rows, patch (B, K, 3) the network's input patch (query at the origin), all in the PCA frame, K >= M;
     confidence (B,) float >= 0, c_i of each sample (docs/method.md §7), or None for all ones.
Out: ``per_sample_losses`` -> {term: (B,)}; ``total_loss`` -> (scalar L, {term: scalar}) with
     L = sum_t lambda_t term_t. Terms, in that order: "transform" (L1), "z" (L2), "center" (L3), "weight" (L4),
     "consistency" (L5). L3-L5 are c_i * loss_i averaged over the batch, not divided by sum c (§9.5);
     L1 and L2 are plain batch means. The dict holds the terms before their lambdas.
Predictions are compared in the PCA frame, mapped back by R.T (docs/method.md §3.3). Normals are unit vectors and
the sine losses |a x b| = |sin angle| are sign-free.
"""
from __future__ import annotations

from typing import NamedTuple

import torch

from stages.model.config import TERMS, LossConfig
from stages.model.network import NetworkOutput, to_pca_frame

# Weight-loss bandwidth delta = max(floor, gamma * mean_k e_k + eps), e_k the squared plane distances (§9.2).
_DELTA_FLOOR = 0.05**2
_DELTA_GAMMA = 0.3
_DELTA_EPS = 1e-5


class LossTargets(NamedTuple):
    """normal (B, 3) GT query normal; patch_normals (B, K, 3) GT normals of the patch rows; patch (B, K, 3) the
    input patch; all PCA frame, K >= M, rows sorted by distance as the network saw them."""

    normal: torch.Tensor
    patch_normals: torch.Tensor
    patch: torch.Tensor


def sine_loss(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """|a x b| over the last axis: (..., 3), (..., 3) -> (...). For unit vectors, |sin| of their angle:
    0 for parallel or antiparallel, 1 for perpendicular."""
    _check_shapes(a=(a, ("...", 3)), b=(b, ("...", 3)))
    if a.shape != b.shape:
        raise ValueError(f"b must have the shape of a {tuple(a.shape)}; got {tuple(b.shape)}")
    return torch.linalg.cross(a, b, dim=-1).norm(dim=-1)


def transform_loss(rotation: torch.Tensor, *, form: str = "elementwise") -> torch.Tensor:
    """L1 per sample, rotation (B, 3, 3) -> (B,). form "elementwise": mean_ij (R_ij R_ji - I_ij)^2 (ZTEE, §9.3),
    0 only for diagonal sign matrices; "matrix": sum_ij (I - R R.T)_ij^2, 0 for every orthonormal R."""
    _check_shapes(rotation=(rotation, ("B", 3, 3)))
    identity = torch.eye(3, dtype=rotation.dtype, device=rotation.device)
    if form == "elementwise":
        return (rotation * rotation.transpose(1, 2) - identity).square().mean(dim=(1, 2))
    if form == "matrix":
        return (identity - rotation @ rotation.transpose(1, 2)).square().sum(dim=(1, 2))
    raise ValueError(f"form must be one of ('elementwise', 'matrix'); got {form!r}")


def z_direction_loss(normal: torch.Tensor, rotation: torch.Tensor) -> torch.Tensor:
    """L2 per sample: |(n_gt @ R) x z|, the sine between the QSTN-rotated GT normal and the z axis.

    normal: (B, 3) GT normals, PCA frame. rotation: (B, 3, 3). -> (B,), 0 when R maps n_gt to +-z.
    """
    _check_shapes(normal=(normal, ("B", 3)), rotation=(rotation, ("B", 3, 3)))
    z = torch.tensor([0.0, 0.0, 1.0], dtype=normal.dtype, device=normal.device).expand_as(normal)
    return sine_loss((normal.unsqueeze(1) @ rotation).squeeze(1), z)


def weight_targets(points: torch.Tensor, normal: torch.Tensor) -> torch.Tensor:
    """GT point weights w_k = exp(-e_k / delta) of L4 (docs/method.md §3.3, §9.2).

    points: (B, M, 3), patch rows 0..M-1 (row 0 the query). normal: (B, 3) GT normal, same frame.
    The rows are re-centred on row 0 and divided by their largest norm; e_k = (p_k . n)^2 and
    delta = max(0.05^2, 0.3 mean_k e_k + 1e-5), divided by delta itself, not delta^2. -> (B, M) in (0, 1].
    """
    _check_shapes(points=(points, ("B", "M", 3)), normal=(normal, ("B", 3)))
    local = points - points[:, :1]
    # A patch whose M rows all sit on the query has no scale; the clamp makes its e_k 0 (weights 1), not NaN.
    local = local / local.norm(dim=2, keepdim=True).amax(dim=1, keepdim=True).clamp_min(1e-12)
    e = (local @ normal.unsqueeze(2)).squeeze(2).square()
    delta = (_DELTA_GAMMA * e.mean(dim=1, keepdim=True) + _DELTA_EPS).clamp_min(_DELTA_FLOOR)
    return torch.exp(-e / delta)


def weight_loss(weights: torch.Tensor, patch: torch.Tensor, normal: torch.Tensor) -> torch.Tensor:
    """L4 per sample: mean_k (w_pred,k - w_gt,k)^2 over the M weighted rows.

    weights: (B, M) predicted. patch: (B, K, 3), K >= M, PCA frame; its first M rows are used.
    normal: (B, 3) GT normal, PCA frame. -> (B,). The targets depend on the data alone.
    """
    sizes = _check_shapes(weights=(weights, ("B", "M")), patch=(patch, ("B", "K", 3)), normal=(normal, ("B", 3)))
    _check_rows(sizes, "patch")
    return (weights - weight_targets(patch[:, : sizes["M"]], normal)).square().mean(dim=1)


def consistency_loss(weights: torch.Tensor, normals: torch.Tensor, target: torch.Tensor, *,
                     form: str = "sin") -> torch.Tensor:
    """L5 per sample: mean_k w_pred,k D(n_pred,k, n_gt,k) over the M rows (a mean, not a sum: §9.4).

    weights: (B, M) predicted. normals: (B, M, 3) predicted neighbour normals, PCA frame. target: (B, K, 3),
    K >= M, GT patch normals, PCA frame; its first M rows are used. form: "sin" (|a x b|) or "mse" (|a - b|^2).
    -> (B,). The weights keep their gradient, as in SHS.
    """
    sizes = _check_shapes(weights=(weights, ("B", "M")), normals=(normals, ("B", "M", 3)),
                          target=(target, ("B", "K", 3)))
    _check_rows(sizes, "target")
    target = target[:, : sizes["M"]]
    if form == "sin":
        distance = sine_loss(normals, target)
    elif form == "mse":
        distance = (normals - target).square().sum(dim=2)
    else:
        raise ValueError(f"form must be one of ('sin', 'mse'); got {form!r}")
    return (weights * distance).mean(dim=1)


def per_sample_losses(outputs: NetworkOutput, targets: LossTargets,
                      config: LossConfig = LossConfig()) -> dict[str, torch.Tensor]:
    """The five terms per sample, {term: (B,)} in ``TERMS`` order, before lambdas and confidences."""
    if not isinstance(config, LossConfig):
        raise ValueError(f"config must be a LossConfig; got {type(config).__name__}")
    rotation = outputs.rotation
    return {
        "transform": transform_loss(rotation, form=config.transform_form),
        "z": z_direction_loss(targets.normal, rotation),
        "center": sine_loss(to_pca_frame(outputs.normal, rotation), targets.normal),
        "weight": weight_loss(outputs.weights, targets.patch, targets.normal),
        "consistency": consistency_loss(outputs.weights, to_pca_frame(outputs.neighbour_normals, rotation),
                                        targets.patch_normals, form=config.consistency),
    }


def total_loss(outputs: NetworkOutput, targets: LossTargets, confidence: torch.Tensor | None = None,
               config: LossConfig = LossConfig()) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """(L, {term: scalar}): L = sum_t lambda_t term_t; "center", "weight" and "consistency" are
    mean_i c_i loss_i, "transform" and "z" mean_i loss_i. confidence: (B,) float, or None for c_i = 1."""
    per_sample = per_sample_losses(outputs, targets, config)
    if confidence is not None:
        _check_shapes(confidence=(confidence, (len(per_sample["z"]),)))
        for term in ("center", "weight", "consistency"):
            per_sample[term] = confidence.to(per_sample[term].dtype) * per_sample[term]
    terms = {term: value.mean() for term, value in per_sample.items()}
    total = sum(getattr(config, f"lambda_{term}") * terms[term] for term in TERMS)
    return total, terms


def _check_rows(sizes: dict[str, int], name: str) -> None:
    if sizes["K"] < sizes["M"]:
        raise ValueError(f"{name} rows K must be >= M = {sizes['M']} weighted rows; got K = {sizes['K']}")


def _check_shapes(**named: tuple[torch.Tensor, tuple]) -> dict[str, int]:
    """Each name=(tensor, dims) must be a float tensor of those dims: an int is a fixed size, a letter a size
    shared by every tensor that names it, "..." any leading dims. -> {letter: size}; else ValueError."""
    sizes: dict[str, int] = {}
    for name, (tensor, dims) in named.items():
        ok = isinstance(tensor, torch.Tensor) and tensor.is_floating_point()
        bound = dict(sizes)
        if ok and dims[0] == "...":
            ok = tensor.ndim >= len(dims) - 1 and tensor.shape[-1] == dims[-1]
        elif ok:
            ok = tensor.ndim == len(dims) and all(
                size == (dim if isinstance(dim, int) else bound.setdefault(dim, size))
                for dim, size in zip(dims, tensor.shape, strict=True))
        if ok:
            sizes = bound
        else:
            known = [f"{d} = {sizes[d]}" for d in dims if isinstance(d, str) and d in sizes]
            shape = ", ".join(map(str, dims)) + ("," if len(dims) == 1 else "")
            expected = f"({shape})" + (f" with {', '.join(known)}" if known else "")
            got = f"{tensor.dtype} {tuple(tensor.shape)}" if isinstance(tensor, torch.Tensor) else type(tensor).__name__
            raise ValueError(f"{name} must be a float tensor {expected}; got {got}")
    return sizes
