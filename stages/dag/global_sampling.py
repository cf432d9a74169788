"""Stage ``global_sampling``: D global samples of r' points per query by the paper's eq. 1 (docs/method.md §2.4)
-> idx (D,Q,L) int32 (-1 fill when N < L), dmax (Q,) f32; attrs ``draws`` and ``seed`` (the shape's entropy).

Only the first L = ``keep`` ids of each r'-draw are drawn and stored: the first L of the sequential draw are
themselves its law's first L, and a network reads no more than its R. ``keep`` left unset is the largest R the plan's
readers (train, predict, pretrained) take, and r' where nothing reads the stores.

``dmax`` and each row's uniform set U (the paper's random set) define its probabilities. U is not stored (it would
be 40% of the stage's bytes): it is the first draw of the row's own generator,
``stages.ops.global_sampling.random_set(attrs["seed"], draw, query, N, r')``, and ``sampling_weights`` rebuilds the
weights from it. Seeds are per (shape, draw, query).
``train`` reads the first R points of each draw, so the plan refuses an r' below its profile's R.
"""
from __future__ import annotations

import zlib

from pydantic import Field, model_validator

from pipeline.context import Context
from pipeline.interrupts import unit_threads
from pipeline.stage import Dep, Output, Params, Result, Stage
from pipeline.validation import SEED_MAX
from stages.ops.global_sampling import global_sample

NAME = "global_sampling"
# bumped whenever the same inputs would give other bytes, so no store of other code is reused (the git log of this
# file says what each bump changed)
VERSION = 4


class GlobalSamplingParams(Params):
    r: int = Field(1200, ge=1, description="r', points per global sample")
    keep: int | None = Field(None, ge=1, description="the first ids of each draw stored (None: as many as the plan's "
                                                     "readers take, r' if none)")
    draws_train: int = Field(1, ge=1, description="draws per query on training shapes")
    draws_test: int = Field(1, ge=1, description="draws per query on test shapes")
    seed: int = Field(0, ge=0, le=SEED_MAX)

    @model_validator(mode="after")
    def _keep_within_r(self) -> "GlobalSamplingParams":
        if self.keep is not None and self.keep > self.r:
            raise ValueError(f"keep = {self.keep} must be <= r = {self.r}")
        return self


OUTPUTS = (
    Output("idx", ("D", "Q", "R"), "int32", fill=-1, chunks=(1, 1024, None)),
    Output("dmax", ("Q",), "float32"),
)


def compute(ctx: Context, params: GlobalSamplingParams) -> Result:
    points = ctx.load("source")["points"]
    queries = ctx.load("queries")
    draws = params.draws_train if queries.attrs["role"] == "train" else params.draws_test
    seed = [params.seed, zlib.crc32(ctx.member.encode())]
    sample = global_sample(points, queries["ids"], params.r, keep=params.keep, draws=draws, seed=seed,
                           workers=unit_threads())
    return Result({"idx": sample.idx, "dmax": sample.dmax}, {"draws": draws, "seed": seed})


STAGE = Stage(NAME, VERSION, compute, OUTPUTS, params=GlobalSamplingParams, deps=(Dep("source"), Dep("queries")),
              description="eq. 1 global samples per query, with what defines their probabilities")
