"""A toy dataset kind, ``toy_clouds``, as a new kind is added: this one module and one
``stages.datasets.register(KIND)``.

An entry names a folder; each ``<shape>.cloud`` in it is a shape, one point per line ``x y z nx ny nz``. Every
shape is a test shape of one column, ``Toy``; its first ``pidx`` points are the evaluation points.
"""
from pathlib import Path
from typing import Literal

import numpy as np
from pydantic import Field

from pipeline.datasets import DatasetView
from pipeline.errors import InputError, SetupError
from stages.kinds.base import DatasetKind, Entry, expand_root


class ToyClouds(Entry):
    kind: Literal["toy_clouds"]
    root: str
    pidx: int = Field(10, ge=1, description="evaluation points per cloud: the first ones")


def resolve(entry) -> DatasetView:
    root = expand_root(entry, entry.model.root)
    shapes = tuple(sorted(p.stem for p in root.glob("*.cloud")))
    if not shapes:
        raise SetupError(f"{entry.where}: dataset {entry.name!r}: {root} has no .cloud files")
    meta = {s: {"kind": "toy_clouds", "file": str(root / f"{s}.cloud"), "pidx": entry.model.pidx} for s in shapes}
    return DatasetView(entry.name, shapes, {"train": (), "test/Toy": shapes}, meta, entry)


def read(shape: str, meta: dict, params) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    table = np.loadtxt(meta["file"], ndmin=2)
    if table.shape[1] != 6:
        raise InputError(f"{meta['file']}: expected 6 columns, found {table.shape[1]}")
    normals = table[:, 3:] / np.linalg.norm(table[:, 3:], axis=1, keepdims=True)
    pidx = np.arange(min(meta["pidx"], len(table)), dtype=np.int32)
    return table[:, :3].astype(np.float32), normals.astype(np.float32), pidx


KIND = DatasetKind("toy_clouds", ToyClouds, resolve, read,
                   input_files=lambda shape, meta: [Path(meta["file"])],
                   key_extra=lambda shape, meta: {"pidx": meta["pidx"]})
