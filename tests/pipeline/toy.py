"""A toy domain for engine tests: per-shape ``gen`` -> per-shape ``double`` -> global ``total``.

Every compute appends ``<stage> <shape>`` to the file named by $TOY_LOG (when set), so tests can count how often a
unit was really computed, across processes. ``python -m tests.pipeline.toy ARGS`` is its CLI.
"""
from __future__ import annotations

import multiprocessing
import os
import sys
import time
from pathlib import Path
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from pipeline.cli import main as engine_main
from pipeline.datasets import DatasetView
from pipeline.errors import InputError
from pipeline.stage import Dep, Output, Params, Pipeline, Result, Stage


class ToyKind(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)
    kind: Literal["toy"]
    shapes: dict[str, int]
    fail: list[str] = Field(default_factory=list)


def _log(stage: str, shape: str | None) -> None:
    path = os.environ.get("TOY_LOG")
    if path:
        with open(path, "a", encoding="utf-8") as fh:
            fh.write(f"{stage} {shape}\n")


class GenParams(Params):
    scale: float = Field(1.0, gt=0)
    rows: int = Field(1, ge=1)
    sleep: float = Field(0.0, ge=0)


def gen(ctx, params: GenParams) -> Result:
    _log("gen", ctx.member)
    if ctx.member in ctx.dataset.entry.model.fail:
        raise InputError(f"{ctx.member}.txt:3: toy failure")
    if params.sleep:
        # a lock made by the unit, as numcodecs makes one on a worker's first chunk: a processes worker killed
        # while it holds it must leave no semaphore for the resource tracker to call leaked
        lock = multiprocessing.Lock()
        with lock:
            time.sleep(params.sleep)
    n = ctx.dataset.meta[ctx.member]["n"]
    values = (np.arange(n * params.rows * 3, dtype=np.float32).reshape(n * params.rows, 3) * params.scale)
    return Result({"values": values, "ids": np.arange(n * params.rows, dtype=np.int32)}, {"n": n})


def double(ctx, params) -> Result:
    _log("double", ctx.member)
    return Result({"values": ctx.load("gen")["values"] * 2})


def total(ctx, params) -> Result:
    _log("total", ctx.member)
    stores = ctx.load_all("double")
    return Result({"sums": np.array([stores[s]["values"].sum() for s in sorted(stores)], dtype=np.float64)})


def resolve(entry, name) -> DatasetView:
    shapes = tuple(entry.model.shapes)
    return DatasetView(name, shapes, {"all": shapes}, {s: {"n": n} for s, n in entry.model.shapes.items()}, entry)


def make_pipeline(gen_version: int = 1) -> Pipeline:
    return Pipeline(
        stages=(
            Stage("total", 1, total, (Output("sums", ("S",), "float64"),),
                  deps=(Dep("double"),), scope="global"),
            Stage("double", 1, double, (Output("values", ("N", 3), "float32", chunk_rows=64),),
                  deps=(Dep("gen"),)),
            Stage("gen", gen_version, gen,
                  (Output("values", ("N", 3), "float32", chunk_rows=64), Output("ids", ("N",), "int32", fill=-1)),
                  params=GenParams),
        ),
        resolve_dataset=resolve,
        dataset_kinds={"toy": ToyKind},
    )


PIPELINE = make_pipeline(int(os.environ.get("TOY_GEN_VERSION", "1")))
MANIFEST = Path(__file__).with_name("toy_manifest.yaml")


def main(argv=None) -> int:
    return engine_main(argv, pipeline=PIPELINE, shipped_manifest=MANIFEST, prog="toy")


if __name__ == "__main__":
    sys.exit(main())
