"""Stage ``queries``: which points of a shape get patches -> ids (Q,) int32.

Test shapes: their ``.pidx`` points, in file order. Training shapes: a seeded pool of ``pool`` distinct points
(all points when the cloud is smaller or ``pool`` is ``all``), sorted for locality of the later gathers.

The ids depend on the cloud's role in its dataset, and one cloud may be a training cloud of one dataset and a test
cloud of another (synth-val tests on synth's training clouds) in one cache, so the role is part of the key
(``key_extra``): the test role's only, so that every training unit keeps the key it had before the role was keyed.
"""
from __future__ import annotations

import zlib
from typing import Literal

import numpy as np
from pydantic import Field

from pipeline.context import Context
from pipeline.datasets import DatasetView
from pipeline.stage import Dep, Output, Params, Result, Stage
from pipeline.validation import SEED_MAX

NAME = "queries"
VERSION = 1


class QueriesParams(Params):
    pool: int | Literal["all"] = Field(20000, description="training queries per shape (docs/method.md §2.2), or 'all'")
    seed: int = Field(0, ge=0, le=SEED_MAX)


OUTPUTS = (Output("ids", ("Q",), "int32", fill=-1),)


def training_pool(n_points: int, pool: int | str, shape: str, seed: int) -> np.ndarray:
    """(Q,) int32 sorted distinct ids: ``pool`` of the ``n_points`` ids drawn by a generator seeded with (seed,
    crc32 of the shape name), or all of them."""
    if pool == "all" or pool >= n_points:
        return np.arange(n_points, dtype=np.int32)
    rng = np.random.default_rng([seed, zlib.crc32(shape.encode())])
    return np.sort(rng.choice(n_points, size=int(pool), replace=False)).astype(np.int32)


def compute(ctx: Context, params: QueriesParams) -> Result:
    source = ctx.load("source")
    if ctx.dataset.in_group(ctx.member, "train"):
        ids = training_pool(source.attrs["n_points"], params.pool, ctx.member, params.seed)
        role = "train"
    else:
        ids, role = np.asarray(source["pidx"], dtype=np.int32), "test"
    return Result({"ids": ids}, {"role": role})


def role_key(view: DatasetView, shape: str | None, params: QueriesParams) -> dict | None:
    """{"role": "test"} for a cloud this dataset tests on, None (nothing added to the key) for a training cloud."""
    return None if view.in_group(shape, "train") else {"role": "test"}


STAGE = Stage(NAME, VERSION, compute, OUTPUTS, params=QueriesParams, deps=(Dep("source"),), key_extra=role_key,
              description="query ids: pidx for test shapes, a seeded pool for training shapes")
