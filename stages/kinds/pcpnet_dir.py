"""Dataset kind ``pcpnet_dir``: a folder of PCPNet files (``X.xyz``, ``X.normals``, ``X.pidx``) and list files.

``train`` names the training lists (may be empty: a test-only dataset such as FamousShape or SceneNN, predicted by
another dataset's network, ``params: {predict: {model: NAME}}``); ``test`` maps table columns to list files, any
column names in the order given (default the six PCPNet columns and lists; SceneNN has Clean and Noise).
"""
from __future__ import annotations

import hashlib
from pathlib import Path
from typing import Annotated, Literal

import numpy as np
from pydantic import Field

from pipeline.datasets import DatasetView
from pipeline.errors import InputError, SetupError
from pipeline.files import read_regular
from pipeline.manifest import ManifestEntry
from stages.formats.pcpnet_io import check_unit_normals, parse_float_table, parse_pidx, read_list_file
from stages.kinds.base import DatasetKind, Entry, expand_root

PCPNET_TEST_LISTS = {
    "None": "testset_no_noise.txt",
    "0.12%": "testset_low_noise.txt",
    "0.6%": "testset_med_noise.txt",
    "1.2%": "testset_high_noise.txt",
    "Striped": "testset_vardensity_striped.txt",
    "Gradient": "testset_vardensity_gradient.txt",
}
# a shape's files, in the order the source stage reads them
SUFFIXES = (".xyz", ".normals", ".pidx")


class PcpnetDir(Entry):
    """A folder in the PCPNet layout. ``root`` may use ``${VAR}``; relative paths are from the manifest file."""

    kind: Literal["pcpnet_dir"]
    root: str
    train: list[str] = Field(default_factory=lambda: ["trainingset_whitenoise.txt"],
                             description="training list files; empty for a test-only dataset")
    test: dict[Annotated[str, Field(min_length=1)], str] = Field(
        default_factory=lambda: dict(PCPNET_TEST_LISTS), min_length=1,
        description="table column -> list file, in table order")
    checksums: dict[str, str] = Field(default_factory=dict)
    hint: str = Field("", description="what to set when root is missing (appended to that error)")


def resolve(entry: ManifestEntry) -> DatasetView:
    model: PcpnetDir = entry.model  # type: ignore[assignment]
    root = expand_root(entry, model.root, model.hint)
    if not root.is_dir():
        raise SetupError(f"{entry.where}: dataset {entry.name!r}: root {root} is not a folder"
                         + (f"; {model.hint}" if model.hint else ""))
    groups: dict[str, list[str]] = {"train": []}
    listed: dict[str, tuple[str, int]] = {}
    lists = [("train", name) for name in model.train] + [(f"test/{col}", name) for col, name in model.test.items()]
    missing = [name for _, name in lists if not (root / name).exists()]  # a folder: read_list_file says so
    if missing:
        raise SetupError(f"{entry.where}: dataset {entry.name!r} is incomplete: {root} has no "
                         f"{', '.join(missing)}" + (f"; {model.hint}" if model.hint else ""))
    for group, list_name in lists:
        try:
            names = read_list_file(root / list_name)
        except InputError as exc:
            raise SetupError(str(exc)) from None
        if not names:  # a column or a training set of no shapes is a list left empty by mistake
            raise SetupError(f"{root / list_name}: names no shapes (an empty list file)")
        for shape, line in names:
            groups.setdefault(group, [])
            if shape not in groups[group]:
                groups[group].append(shape)
            listed.setdefault(shape, (list_name, line))
    shapes = tuple(listed)
    meta = {s: {"kind": "pcpnet_dir", "root": str(root), "listed_in": list(listed[s]),
                "checksums": {n: d for n, d in model.checksums.items() if n.rsplit(".", 1)[0] == s}}
            for s in shapes}
    return DatasetView(entry.name, shapes, {g: tuple(m) for g, m in groups.items()}, meta, entry)


def input_files(shape: str, meta: dict) -> list[Path]:
    root = Path(meta["root"])
    return [root / f"{shape}{suffix}" for suffix in SUFFIXES if (root / f"{shape}{suffix}").is_file()]


def _read(path: Path, meta: dict) -> bytes:
    if not path.exists():
        list_name, line = meta["listed_in"]
        raise InputError(f"{list_name}:{line}: names shape {path.stem!r} but {path} is missing")
    data = read_regular(path, InputError)
    expected = meta["checksums"].get(path.name)
    if expected is not None:
        actual = hashlib.sha256(data).hexdigest()
        if actual != expected:
            raise InputError(f"{path}: checksum mismatch (manifest {expected[:12]}…, file {actual[:12]}…)")
    return data


def read(shape: str, meta: dict, params) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The shape's three files, each checked against the others; GT normals within ``params.normal_tolerance`` of
    unit length."""
    root = Path(meta["root"])
    xyz_path, normals_path, pidx_path = (root / f"{shape}{s}" for s in SUFFIXES)
    points = parse_float_table(xyz_path, _read(xyz_path, meta))
    normals_data = _read(normals_path, meta)
    normals = parse_float_table(normals_path, normals_data)
    if normals.shape[0] != points.shape[0]:
        raise InputError(f"{normals_path}: {normals.shape[0]} normals for {points.shape[0]} points in {xyz_path.name}")
    normals = check_unit_normals(normals_path, normals, params.normal_tolerance, normals_data)
    pidx = parse_pidx(pidx_path, _read(pidx_path, meta), points.shape[0])
    return points.astype(np.float32), normals.astype(np.float32), pidx


# the files alone decide a cloud: their checksums are in the key, nothing else is
KIND = DatasetKind("pcpnet_dir", PcpnetDir, resolve, read, input_files)
