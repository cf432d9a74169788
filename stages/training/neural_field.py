"""A per-shape neural gradient field fitted to a cloud without GT normals (NeuralGF, docs/method.md §5.1).

    fit_neural_gf(points (N,3) f32|f64, config, seed=2023) -> NeuralGFModel
    gradient_normals(model, points (Q,3) f32|f64)            -> (Q,3) f32 unit, normalise(g0 + g1), INWARD
    outward_normals(model, points (N,3) f32|f64)             -> (N,3) f32 unit, the field turned outward
    orient_neural_gf(points (N,3), normals (N,3), config, seed=2023) -> (N,3) f32, normals[i] times +-1

The field f: R^3 -> R is an MLP (ReLU, ``hidden_layers`` x ``hidden_width``, the input re-concatenated before the
middle layer and the sum scaled by 1/sqrt(2)) on coordinates centred on the bounding-box centre and divided by the
largest bounding-box extent. Geometric initialisation makes f about 0.5 - |x| > 0 inside, and training normally
keeps that sign, so the gradient points INWARD (docs/method.md §5.1, §9.10); ``outward_normals`` turns it outward and
checks the result globally. With g_hat the unit gradient, a query q moves twice:
q1 = q - f(q) g_hat(q), and the normal is normalise(g_hat(q) + g_hat(q1)).

Training (every iteration; weights and terms as in §5.1): B_q noisy queries plus B_r raw points,
  sum over m in (8, 4, 1) of mean || (q - mean of its m nearest raw points) - f0 g0 ||       (queries only)
  + 0.3 mean || x - f0 g0 - f1 g1 - target ||   (target: a query's nearest raw point; a raw point itself)
  + 10 mean f0(raw)^2 + 10 mean f1^2 + 0.01 mean exp(-60 |f0|) (1 - cos(g0, g1)),
with f0, g0 at x and f1, g1 at x1 = x - f0 g0. Queries are ``copies`` noisy copies of the cloud, point i displaced
by N(0, 1) * sigma_i * dis_scale', sigma_i the distance to its dis_k-th neighbour and dis_scale' = dis_scale *
max(1, sqrt(N / 20000)). Adam; the learning rate rises linearly over ``warmup_iterations`` and then falls along a
half cosine to 0 at ``iterations``.

Randomness (initialisation, query noise, batch sampling) comes only from ``seed``: on CPU a fit is reproducible
bit for bit in one environment (same torch build and thread count). On CUDA kernels may not be deterministic.
Fitting and evaluation check ``pipeline.interrupts.check_interrupted`` every iteration and block.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np
import torch
import torch.nn.functional as F
from pydantic import Field, model_validator
from torch import nn

from pipeline.interrupts import check_interrupted
from pipeline.validation import Float, Int, Invalid, NonNegativeInt, check, config_dataclass
from stages.ops._checks import check_float_rows, check_points
from stages.ops.knn import KnnIndex
from stages.ops.orient_mst import sign_correct
from stages.training.threads import fixed_threads

__all__ = ["PAPER_SEED", "NeuralGFConfig", "NeuralGFModel", "fit_neural_gf", "gradient_normals", "outward_normals",
           "orient_neural_gf"]

# Fixed parts of §5.1, not tuning knobs.
_INIT_BIAS = 0.5  # last-layer bias of the geometric init: the zero level starts near |x| = 0.5, the unit box's size
_LOSS_NEIGHBOURS = (8, 4, 1)  # the three offset terms use the mean of these many nearest raw points
_WEIGHT_DISTANCE = 0.3
_WEIGHT_ZERO = 10.0
_WEIGHT_CONSISTENCY = 0.01
_CONSISTENCY_SHARPNESS = 60.0
# NeuralGF makes max(10, 10**6 // N) noisy copies (about a million queries for small clouds, ten copies from 100k)
# and enlarges the displacement when N exceeds 20000.
_COPIES_QUERY_BUDGET = 1_000_000
_COPIES_MIN = 10
_DIS_SCALE_REFERENCE_N = 20_000
PAPER_SEED = 2023  # NeuralGF's default seed (docs/method.md §5.1)


@config_dataclass
class NeuralGFConfig:
    """Settings of one fit; the defaults are docs/method.md §5.1's (``paper()``), meant for a GPU.

    hidden_layers: hidden ReLU layers, int >= 2, default 8; the input is re-concatenated before layer
        hidden_layers // 2.
    hidden_width: units per hidden layer, int >= 8, default 256.
    iterations: optimiser steps, int >= 1, default 20000.
    warmup_iterations: linear learning-rate warm-up, int in [0, iterations), default 10000.
    lr: peak Adam learning rate, float > 0, default 1e-3 (NeuralGF uses 2e-3 on FamousShape, 1e-5 on scans).
    queries_per_iteration: noisy queries per step (B_q), int >= 1, default 5000; at most the number of queries.
    raw_per_iteration: raw points per step (B_r), int >= 1, default 2500; at most N.
    copies: noisy copies of the cloud, int >= 1, or None (default) for NeuralGF's max(10, 10**6 // N).
    dis_k: sigma_i is the distance to the dis_k-th neighbour, int >= 1, default 25 (NeuralGF's PCPNet setting).
    dis_scale: displacement scale before the sqrt(N / 20000) enlargement, float > 0, default 0.15.
    inference_block: points per forward pass when evaluating normals, int >= 1, default 200000.
    device: "auto" (CUDA when available, else CPU), "cpu" or "cuda"; default "auto".
    threads: torch's CPU intra-op threads while fitting and evaluating, int >= 1, or None (default) to keep torch's
        setting. It is set for the call and restored after, for the calling thread (torch's OpenMP backend keeps
        the count per thread once that thread has run torch code, so concurrent fits in threads keep theirs).
    A bad value raises ValueError (``pipeline.validation`` wording).
    """

    hidden_layers: Int = Field(8, ge=2)
    hidden_width: Int = Field(256, ge=8)
    iterations: Int = Field(20_000, ge=1)
    warmup_iterations: Int = Field(10_000, ge=0)
    lr: Float = Field(1e-3, gt=0, allow_inf_nan=False)
    queries_per_iteration: Int = Field(5000, ge=1)
    raw_per_iteration: Int = Field(2500, ge=1)
    copies: Int | None = Field(None, ge=1)
    dis_k: Int = Field(25, ge=1)
    dis_scale: Float = Field(0.15, gt=0, allow_inf_nan=False)
    inference_block: Int = Field(200_000, ge=1)
    device: Literal["auto", "cpu", "cuda"] = "auto"
    threads: Int | None = Field(None, ge=1)

    @model_validator(mode="after")
    def _check_warmup(self) -> NeuralGFConfig:
        if self.warmup_iterations >= self.iterations:
            raise Invalid("warmup_iterations", f"< iterations = {self.iterations}", self.warmup_iterations)
        return self

    @classmethod
    def paper(cls) -> NeuralGFConfig:
        """docs/method.md §5.1 as published: 8 x 256, 20000 iterations of 5000 + 2500 points. GPU minutes per shape."""
        return cls()

    @classmethod
    def cpu(cls) -> NeuralGFConfig:
        """A reduced profile for CPUs: a 100k cloud in about a minute on 2 shared cores (benchmarks/orientation.py).

        Only the budget shrinks: 4 x 128 instead of 8 x 256, 500 iterations of 2000 + 1000 points, 2 noisy copies;
        losses, sampling and the schedule's shape (warm-up for the first half) stay. The short run needs a larger peak
        rate (5e-3; 2e-3 left a torus knot's thin tube wrongly signed more often). One torch thread: these small
        matrices gain little from a second one, and on a shared, oversubscribed machine two threads ran 7-10x slower.
        """
        return cls(hidden_layers=4, hidden_width=128, iterations=500, warmup_iterations=250, lr=5e-3,
                   queries_per_iteration=2000, raw_per_iteration=1000, copies=2, threads=1)


@dataclass(frozen=True, eq=False)
class NeuralGFModel:
    """A fitted field and the normalisation it was fitted in.

    network: the MLP f, on ``device``, taking (B, 3) normalised coordinates to (B, 1) values (> 0 inside).
    centre: (3,) float64, the bounding-box centre of the fitted cloud; scale: its largest bounding-box extent.
    losses: (iterations,) float32, the total training loss of each iteration.
    config: the settings of the fit.
    """

    network: nn.Module
    centre: np.ndarray
    scale: float
    losses: np.ndarray
    config: NeuralGFConfig

    @property
    def device(self) -> torch.device:
        """Where the network's parameters live."""
        return next(self.network.parameters()).device


def fit_neural_gf(points: np.ndarray, config: NeuralGFConfig, seed: int = PAPER_SEED) -> NeuralGFModel:
    """Fit the field of docs/method.md §5.1 to one cloud (no normals used).

    Args:
        points: (N, 3) float32 or float64, finite, not all equal; N >= max(dis_k + 1, 8).
        config: a NeuralGFConfig (``NeuralGFConfig.cpu()`` for CPU budgets, ``.paper()`` for §5.1).
        seed: non-negative int; the only source of randomness.

    Returns:
        NeuralGFModel; evaluate it with ``gradient_normals`` or ``outward_normals``.
    """
    points = check_points(points)
    if not isinstance(config, NeuralGFConfig):
        raise ValueError(f"config must be a NeuralGFConfig; got {type(config).__name__}")
    check("seed", seed, NonNegativeInt)
    needed = max(config.dis_k + 1, _LOSS_NEIGHBOURS[0])
    if points.shape[0] < needed:
        raise ValueError(
            f"points must hold at least max(dis_k + 1, {_LOSS_NEIGHBOURS[0]}) = {needed} points; got {points.shape[0]}"
        )
    centre, scale = _normalisation(points)
    if scale == 0:
        raise ValueError("points must span a non-zero extent; every point is the same")
    device = _device(config.device)
    cloud = ((points - centre) / scale).astype(np.float32)
    with fixed_threads(config.threads):
        network, losses = _train(cloud, config, int(seed), device)
    return NeuralGFModel(network, centre, scale, losses, config)


def gradient_normals(model: NeuralGFModel, points: np.ndarray) -> np.ndarray:
    """The field's normals normalise(g_hat(q) + g_hat(q1)), q1 = q - f(q) g_hat(q), at each point (§5.1 output).

    Args:
        model: a fitted NeuralGFModel.
        points: (Q, 3) float32 or float64, finite, in the coordinates the model was fitted in.

    Returns:
        (Q, 3) float32 unit rows pointing INWARD (towards f > 0, NeuralGF's sign, docs/method.md §9.10); a zero row
        where the two unit gradients cancel or the field is flat.
    """
    if not isinstance(model, NeuralGFModel):
        raise ValueError(f"model must be a NeuralGFModel; got {type(model).__name__}")
    points = check_points(points)
    cloud = ((points - model.centre) / model.scale).astype(np.float32)
    out = np.empty(cloud.shape, dtype=np.float32)
    block = model.config.inference_block
    # Each point's normal depends on that point alone, so fixed blocks give the same result as NeuralGF's shuffled
    # ones.
    with fixed_threads(model.config.threads), torch.enable_grad():
        for start in range(0, cloud.shape[0], block):
            check_interrupted()
            x = torch.from_numpy(cloud[start:start + block]).to(model.device).requires_grad_(True)
            f0, g0 = _value_and_direction(model.network, x, create_graph=False)
            x1 = (x - f0 * g0).detach().requires_grad_(True)
            _, g1 = _value_and_direction(model.network, x1, create_graph=False)
            out[start:start + block] = F.normalize(g0 + g1, dim=-1).cpu().numpy()
    return out


def outward_normals(model: NeuralGFModel, points: np.ndarray) -> np.ndarray:
    """The field's normals at the points, made OUTWARD: -gradient_normals, negated again by a global check.

    The check is the divergence theorem: for a closed surface and outward normals, the integral of (p - c) . n
    over the surface is 3 x the enclosed volume > 0 for any c. If the sum of (p_i - centre) . n_i over the points is
    negative, training ended with the opposite sign convention (possible on open or thin surfaces), and every row
    is negated. Open surfaces have no inside: there the check only makes the choice reproducible.

    Args:
        model: a fitted NeuralGFModel.
        points: (N, 3) float32 or float64, finite, normally the fitted cloud (the sum is over these points).

    Returns:
        (N, 3) float32 unit rows (zero where ``gradient_normals`` is zero).
    """
    outward = -gradient_normals(model, points)
    spread = np.einsum("ij,ij->", np.asarray(points, dtype=np.float64) - model.centre, outward.astype(np.float64))
    return -outward if spread < 0 else outward


def orient_neural_gf(
    points: np.ndarray, normals: np.ndarray, config: NeuralGFConfig, seed: int = PAPER_SEED
) -> np.ndarray:
    """Orient given normals with a field fitted to the cloud: sign_correct(normals, outward_normals(fit)).

    Only the sign comes from the field (docs/method.md §5.1, "seed use"): n_i = sign(n_field,i . n_i) n_i.

    Args:
        points: (N, 3) float32 or float64, finite; the cloud the field is fitted to (see ``fit_neural_gf``).
        normals: (N, 3) float, finite; normals[i] belongs to points[i], any sign.
        config, seed: as for ``fit_neural_gf``.

    Returns:
        (N, 3) float32: normals[i] or -normals[i], oriented outward where the field is right; a row perpendicular
        to the field keeps its sign.
    """
    points = check_points(points)
    normals = check_float_rows(normals, "normals")
    if normals.shape != points.shape:
        raise ValueError(f"normals must have one row per point (N = {points.shape[0]}, 3); got {normals.shape}")
    return sign_correct(normals, outward_normals(fit_neural_gf(points, config, seed), points))


class _FieldMLP(nn.Module):
    """f: (B, 3) -> (B, 1), NeuralGF's MLP with geometric initialisation, f > 0 inside."""

    def __init__(self, hidden_layers: int, width: int, generator: torch.Generator):
        super().__init__()
        self.skip = hidden_layers // 2
        dims = [3] + [width] * hidden_layers + [1]
        layers = []
        for i in range(hidden_layers + 1):
            # The layer before the skip leaves room for the 3 re-concatenated input coordinates.
            out_dim = dims[i + 1] - 3 if i + 1 == self.skip else dims[i + 1]
            layer = nn.Linear(dims[i], out_dim)
            with torch.no_grad():
                if i == hidden_layers:
                    # Weights near -sqrt(pi / width) make f(x) about 0.5 - |x| at init (SAL's geometric init).
                    layer.weight.normal_(-math.sqrt(math.pi) / math.sqrt(dims[i]), 1e-4, generator=generator)
                    layer.bias.fill_(_INIT_BIAS)
                else:
                    layer.weight.normal_(0.0, math.sqrt(2) / math.sqrt(out_dim), generator=generator)
                    layer.bias.zero_()
            layers.append(layer)
        self.layers = nn.ModuleList(layers)

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        x = points
        last = len(self.layers) - 1
        for i, layer in enumerate(self.layers):
            if i == self.skip:
                x = torch.cat([x, points], dim=-1) / math.sqrt(2)
            x = layer(x)
            if i < last:
                x = F.relu(x)
        return x


def _value_and_direction(
    network: nn.Module, x: torch.Tensor, *, create_graph: bool
) -> tuple[torch.Tensor, torch.Tensor]:
    """(B, 3) positions (requiring grad) -> f (B, 1) and the unit gradient (B, 3) (zero where the gradient is)."""
    value = network(x)
    (grad,) = torch.autograd.grad(value, x, torch.ones_like(value), create_graph=create_graph)
    return value, F.normalize(grad, dim=-1)


def _loss(network: nn.Module, queries: torch.Tensor, neighbours: torch.Tensor, raw: torch.Tensor) -> torch.Tensor:
    """The §5.1 loss of one batch: queries (B_q, 3), their nearest raw points (B_q, 8, 3), raw points (B_r, 3)."""
    n_q = queries.shape[0]
    x = torch.cat([queries, raw]).requires_grad_(True)
    f0, g0 = _value_and_direction(network, x, create_graph=True)
    step0 = f0 * g0
    x1 = x - step0
    f1, g1 = _value_and_direction(network, x1, create_graph=True)

    offsets = queries[:, None, :] - neighbours
    loss = sum(
        torch.linalg.vector_norm(offsets[:, :m].mean(dim=1) - step0[:n_q], dim=-1).mean() for m in _LOSS_NEIGHBOURS
    )
    target = torch.cat([neighbours[:, 0], raw])
    loss = loss + _WEIGHT_DISTANCE * torch.linalg.vector_norm(x1 - f1 * g1 - target, dim=-1).mean()
    loss = loss + _WEIGHT_ZERO * (f0[n_q:] ** 2).mean() + _WEIGHT_ZERO * (f1**2).mean()
    # g0 and g1 are unit (or zero) rows, so their dot product is the cosine.
    cosine = (g0 * g1).sum(dim=-1)
    weight = torch.exp(-_CONSISTENCY_SHARPNESS * f0.abs()).squeeze(-1)
    return loss + _WEIGHT_CONSISTENCY * (weight * (1 - cosine)).mean()


def _train(
    cloud: np.ndarray, config: NeuralGFConfig, seed: int, device: torch.device
) -> tuple[nn.Module, np.ndarray]:
    """Fit the MLP to a normalised (N, 3) float32 cloud; returns it (eval mode) and the (iterations,) losses."""
    rng = np.random.default_rng(seed)
    queries, neighbours = _make_queries(cloud, config, rng)
    raw_t = torch.from_numpy(cloud).to(device)
    queries_t = torch.from_numpy(queries).to(device)
    neighbours_t = torch.from_numpy(neighbours.astype(np.int64)).to(device)
    n_queries = min(config.queries_per_iteration, queries.shape[0])
    n_raw = min(config.raw_per_iteration, cloud.shape[0])

    network = _FieldMLP(config.hidden_layers, config.hidden_width, torch.Generator().manual_seed(seed)).to(device)
    optimiser = torch.optim.Adam(network.parameters(), lr=config.lr)
    losses = torch.empty(config.iterations, device=device)
    for step in range(1, config.iterations + 1):
        check_interrupted()
        for group in optimiser.param_groups:
            group["lr"] = _learning_rate(step, config)
        pick_q = torch.from_numpy(rng.choice(queries.shape[0], n_queries, replace=False)).to(device)
        pick_r = torch.from_numpy(rng.choice(cloud.shape[0], n_raw, replace=False)).to(device)
        loss = _loss(network, queries_t[pick_q], raw_t[neighbours_t[pick_q]], raw_t[pick_r])
        optimiser.zero_grad(set_to_none=True)
        loss.backward()
        optimiser.step()
        # Kept on the device: a .item() per step would synchronise a GPU every iteration.
        losses[step - 1] = loss.detach()
    return network.eval(), losses.cpu().numpy().astype(np.float32)


def _make_queries(
    cloud: np.ndarray, config: NeuralGFConfig, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """(N, 3) normalised cloud -> queries (C N, 3) float32 and their 8 nearest raw points (C N, 8) int32."""
    n = cloud.shape[0]
    index = KnnIndex(cloud)
    # Column 0 of an id query is the point itself, so column dis_k is its dis_k-th neighbour proper.
    sigma = index.query(np.arange(n, dtype=np.int64), config.dis_k + 1).dist[:, -1].astype(np.float64)
    copies = config.copies if config.copies is not None else max(_COPIES_MIN, _COPIES_QUERY_BUDGET // n)
    dis_scale = config.dis_scale * max(1.0, math.sqrt(n / _DIS_SCALE_REFERENCE_N))
    noise = rng.standard_normal((copies, n, 3)) * (sigma * dis_scale)[None, :, None]
    queries = (cloud[None].astype(np.float64) + noise).reshape(-1, 3).astype(np.float32)
    return queries, index.query(queries, _LOSS_NEIGHBOURS[0]).idx


def _normalisation(points: np.ndarray) -> tuple[np.ndarray, float]:
    """Bounding-box centre (3,) float64 and largest extent, NeuralGF's input normalisation."""
    low, high = points.min(axis=0).astype(np.float64), points.max(axis=0).astype(np.float64)
    return (low + high) / 2, float((high - low).max())


def _learning_rate(step: int, config: NeuralGFConfig) -> float:
    """NeuralGF's schedule at step 1..iterations: linear warm-up, then a half cosine down to 0."""
    if step < config.warmup_iterations:
        return config.lr * step / config.warmup_iterations
    progress = (step - config.warmup_iterations) / (config.iterations - config.warmup_iterations)
    return config.lr * 0.5 * (1 + math.cos(math.pi * progress))


def _device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cuda" and not torch.cuda.is_available():
        raise ValueError("NeuralGFConfig.device is 'cuda' but torch finds no CUDA device; use 'auto' or 'cpu'")
    return torch.device(name)
