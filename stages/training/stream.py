"""The training stream: every random choice of an epoch is made up front in the main process, then batches are
assembled by index gathers from shapes' arrays held in memory (docs/method.md §2.2-2.5, §7, §8).
``TrainingBatches`` keeps all training shapes in one ``stages.ops.patches.PatchSource`` on the training device, so
a batch mixing shapes is one set of gathers there (on a CUDA device, without a round trip through the host).

An epoch plan is a list of batches; each batch is (shape index (B,), row (B,), draw (B,)), drawn by ``EpochSampler``
uniformly without replacement from the concatenated query rows of all shapes, with a NumPy generator that keeps
running across epochs (its state is checkpointed). Because the plan fixes everything, any number of DataLoader
workers gives the same batches in the same order, and no worker ever duplicates another's stream.
"""
from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from stages.ops.patches import PatchSource, ShapeArrays


@dataclass
class EpochSampler:
    """sizes: query rows per shape; draws: global-sample draws per shape (D_s); samples: per epoch (capped at the
    total); batch_size: B; seed: the generator's seed."""

    sizes: Sequence[int]
    draws: Sequence[int]
    samples: int
    batch_size: int
    seed: int = 2022

    def __post_init__(self) -> None:
        if len(self.sizes) != len(self.draws) or not self.sizes:
            raise ValueError(f"sizes and draws must be equal-length and non-empty; got {len(self.sizes)}, "
                             f"{len(self.draws)}")
        self.offsets = np.concatenate([[0], np.cumsum(self.sizes)])
        self.rng = np.random.default_rng(self.seed)

    def epoch(self) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
        """The next epoch's batches: (shape (B,), row (B,), draw (B,)) int64 arrays; the last batch may be smaller
        (but never a single sample)."""
        total = int(self.offsets[-1])
        flat = self.rng.choice(total, size=min(self.samples, total), replace=False)
        shape = np.searchsorted(self.offsets, flat, side="right") - 1
        row = flat - self.offsets[shape]
        draw = np.floor(self.rng.random(len(flat)) * np.asarray(self.draws)[shape]).astype(np.int64)
        # a last batch of one sample is dropped: BatchNorm cannot normalise a single sample in training mode
        return [(shape[i:i + self.batch_size], row[i:i + self.batch_size], draw[i:i + self.batch_size])
                for i in range(0, len(flat), self.batch_size) if min(self.batch_size, len(flat) - i) > 1]

    def state(self) -> dict:
        return self.rng.bit_generator.state

    def set_state(self, state: dict) -> None:
        self.rng.bit_generator.state = state


@dataclass(frozen=True)
class TrainingShape:
    """A shape's arrays and the per-query weight of its samples: c_S, c_N or 1 at each query (Q,) f32."""

    arrays: ShapeArrays
    weight: np.ndarray


class TrainingBatches:
    """The training shapes' arrays and weights on ``device`` (a copy of them); called with a plan's batch (shape
    (B,), row (B,), draw (B,)) it returns patch, global_sample, normal, neighbour_normals, frames (as
    ``stages.ops.patches.Batch``) and weight (B,) f32, tensors on the device, in the plan's order."""

    def __init__(self, shapes: Sequence[TrainingShape], m: int, device="cpu"):
        import torch

        self.source = PatchSource([s.arrays for s in shapes], device)
        self.weight = torch.from_numpy(np.concatenate([s.weight for s in shapes]).astype(np.float32)).to(device)
        self.m = m

    def __call__(self, shape: np.ndarray, row: np.ndarray, draw: np.ndarray) -> dict:
        import torch

        batch = self.source.batch(shape, row, draw, self.m)
        rows = torch.from_numpy(self.source.query_offset[shape] + row).to(self.source.device)
        return {**batch._asdict(), "weight": self.weight.index_select(0, rows)}


class PlannedBatches:
    """A torch map-style dataset over an epoch plan: item i is batch i, assembled on whichever worker asks (CPU
    ``TrainingBatches`` only: a DataLoader worker cannot use a CUDA device)."""

    def __init__(self, batches: TrainingBatches, plan: list):
        self.batches, self.plan = batches, plan

    def __len__(self) -> int:
        return len(self.plan)

    def __getitem__(self, i: int) -> dict:
        return self.batches(*self.plan[i])
