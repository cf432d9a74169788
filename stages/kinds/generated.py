"""Dataset kinds ``generated`` and ``mesh_dir``: PCPNet-protocol clouds made by the generator (``stages/synth``).

A ``generated`` dataset takes its shapes from the procedural library (``stages/synth/shapes.py``) and the analytic
shapes; a ``mesh_dir`` takes its meshes from ``root`` (every mesh in that folder) and/or ``meshes`` (files, or
folders of meshes, in place): each is a shape named by its file name without suffix. Their groups are ``train``
(the training shapes at the training noise levels) and the PCPNet columns None, 0.12%, 0.6%, 1.2%, Striped,
Gradient.
"""
from __future__ import annotations

from pathlib import Path
from typing import Literal

import numpy as np
from pydantic import Field

from pipeline.datasets import DatasetView
from pipeline.errors import InputError, SetupError
from pipeline.manifest import ManifestEntry
from pipeline.validation import SEED_MAX
from stages.formats.cloud_io import check_declared_counts, mesh_suffixes
from stages.kinds.base import DatasetKind, Entry, expand_root

NOISE_COLUMNS = {"None": 0.0, "0.12%": 0.01, "0.6%": 0.05, "1.2%": 0.1}
DENSITY_COLUMNS = {"Striped": "_ddist_minmax_layers", "Gradient": "_ddist_minmax"}


class _GeneratedBase(Entry):
    points: int = Field(100_000, ge=100, description="points per cloud (N)")
    pidx: int = Field(5000, ge=1, description="evaluation points per cloud (P)")
    seed: int = Field(0, ge=0, le=SEED_MAX)
    train_noise: list[float] = Field(default_factory=lambda: [0.0, 0.01, 0.05, 0.1])


class MeshDir(_GeneratedBase):
    """The user's meshes (OBJ, OFF, PLY, STL) turned into a PCPNet-protocol benchmark: every mesh of ``root`` and
    ``meshes`` is a test shape in all six columns, except those named in ``train``, which get the training noise
    levels. Paths may use ``${VAR}``; relative ones are from the manifest file."""

    kind: Literal["mesh_dir"]
    root: str | None = Field(None, description="a folder: every mesh in it is a shape")
    meshes: list[str] = Field(default_factory=list,
                              description="more shapes, read in place: mesh files, or folders (every mesh in each)")
    train: list[str] = Field(default_factory=list, description="shapes (file names without suffix) to train on")


class Generated(_GeneratedBase):
    """A benchmark made by the generator from its procedural shape library (``stages/synth/shapes.py``) and the
    analytic shapes. ``train``/``test`` name library shapes (default: every shape of that role)."""

    kind: Literal["generated"]
    train: list[str] | None = None
    test: list[str] | None = None
    analytic: list[str] | None = None


def _generated_view(entry: ManifestEntry, model: _GeneratedBase, train: list[str], test_meshes: list[str],
                    analytic: list[str], sources: dict[str, str]) -> DatasetView:
    """Shapes and groups of a generated benchmark: training shapes at the training noise levels; test shapes in the
    six PCPNet columns (density variants for meshes only)."""
    tag = f"{model.points // 1000}k" if model.points % 1000 == 0 else str(model.points)
    groups: dict[str, list[str]] = {"train": []}
    origin: dict[str, str] = {}

    def add(group: str, base: str, suffix: str) -> None:
        name = f"{base}{tag}{suffix}"
        groups.setdefault(group, []).append(name)
        origin[name] = base

    for base in train:
        for noise in model.train_noise:
            add("train", base, f"_noise_white_{noise:.2e}" if noise else "")
    for column, noise in NOISE_COLUMNS.items():
        for base in test_meshes + analytic:
            add(f"test/{column}", base, f"_noise_white_{noise:.2e}" if noise else "")
    for column, suffix in DENSITY_COLUMNS.items():
        for base in test_meshes:
            add(f"test/{column}", base, suffix)
    shapes = tuple(dict.fromkeys(name for members in groups.values() for name in members))
    meta = {name: {"kind": entry.model.kind, "source": sources[origin[name]], "points": model.points,  # type: ignore[attr-defined]
                   "pidx": min(model.pidx, model.points), "seed": model.seed} for name in shapes}
    return DatasetView(entry.name, shapes, {g: tuple(m) for g, m in groups.items()}, meta, entry)


def resolve_generated(entry: ManifestEntry) -> DatasetView:
    from stages.synth.analytic import ANALYTIC_SHAPES
    from stages.synth.shapes import SHAPES, shape_names

    model: Generated = entry.model  # type: ignore[assignment]
    train = model.train if model.train is not None else shape_names("train")
    test = model.test if model.test is not None else shape_names("test")
    analytic = model.analytic if model.analytic is not None else sorted(ANALYTIC_SHAPES)
    for name in train + test:
        if name not in SHAPES:
            raise SetupError(f"{entry.where}: dataset {entry.name!r}: no library shape {name!r}"
                             f" (known: {', '.join(sorted(SHAPES))})")
    for name in analytic:
        if name not in ANALYTIC_SHAPES:
            raise SetupError(f"{entry.where}: dataset {entry.name!r}: no analytic shape {name!r}"
                             f" (known: {', '.join(sorted(ANALYTIC_SHAPES))})")
    sources = {name: f"library:{name}" for name in train + test} | {name: f"analytic:{name}" for name in analytic}
    return _generated_view(entry, model, train, test, analytic, sources)


def _mesh_files(where: str, path: Path) -> list[Path]:
    """The meshes ``path`` names: itself if it is a mesh file, else every mesh file in the folder."""
    suffixes = mesh_suffixes()
    if path.is_file() and path.suffix.lower() in suffixes:
        return [path]
    if not path.is_dir():
        raise SetupError(f"{where}: {path} is neither a folder nor a mesh file ({', '.join(suffixes)})")
    found = [p for p in sorted(path.iterdir()) if p.suffix.lower() in suffixes]
    if not found:
        raise SetupError(f"{where}: {path} has no mesh files ({', '.join(suffixes)})")
    return found


def resolve_mesh_dir(entry: ManifestEntry) -> DatasetView:
    model: MeshDir = entry.model  # type: ignore[assignment]
    where = f"{entry.where}: dataset {entry.name!r}"
    if model.root is None and not model.meshes:
        raise SetupError(f"{where}: names no meshes (give root, a folder of meshes, and/or meshes, a list of files)")
    roots = [] if model.root is None else [expand_root(entry, model.root)]
    if roots and not roots[0].is_dir():
        raise SetupError(f"{where}: root {roots[0]} is not a folder")
    meshes: dict[str, Path] = {}
    for path in [*roots, *(expand_root(entry, spec) for spec in model.meshes)]:
        for mesh in _mesh_files(where, path):
            # the shape is named by the file's stem, so two files of one stem would be one shape
            if meshes.setdefault(mesh.stem, mesh) != mesh:
                raise SetupError(f"{where}: {meshes[mesh.stem]} and {mesh} would both be shape {mesh.stem!r}")
    unknown = [name for name in model.train if name not in meshes]
    if unknown:
        raise SetupError(f"{where}: train names {unknown[0]!r}, which is none of its meshes")
    test = [name for name in meshes if name not in model.train]
    return _generated_view(entry, model, list(model.train), test, [],
                           {name: f"file:{path}" for name, path in meshes.items()})


def _origin(meta: dict) -> tuple[str, str]:
    """A generated cloud's origin and where: ``library``/``analytic`` and a shape name, or ``file`` and a path."""
    origin, _, where = meta["source"].partition(":")
    return origin, where


def input_files(shape: str, meta: dict) -> list[Path]:
    """A mesh file's cloud is decided by the file; a library or analytic shape's by the generator's code."""
    origin, where = _origin(meta)
    return [Path(where)] if origin == "file" and Path(where).is_file() else []


def key_extra(shape: str, meta: dict) -> dict:
    """What decides a generated cloud besides its name: origin, N, P, seed, the generator's code version and the
    versions of the libraries that shape its geometry."""
    from stages.synth import generator_identity

    origin, _ = _origin(meta)
    return {"origin": origin if origin == "file" else meta["source"], "points": meta["points"], "pidx": meta["pidx"],
            "seed": meta["seed"], "generator": generator_identity()}


def read(shape: str, meta: dict, params) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The generator's cloud of ``shape`` (its name says the noise or density variant); a mesh file's header is
    checked against its body first."""
    from stages.synth.generate import generate_cloud, load_mesh

    origin, where = _origin(meta)
    if origin == "file":
        check_declared_counts(Path(where))
        try:
            source = load_mesh(where)
        except ValueError as exc:
            raise InputError(str(exc)) from None
    else:
        source = where
    cloud = generate_cloud(source, shape, n=meta["points"], seed=meta["seed"], pidx_count=meta["pidx"])
    return cloud["points"], cloud["normals"], cloud["pidx"]


GENERATED = DatasetKind("generated", Generated, resolve_generated, read, input_files, key_extra)
MESH_DIR = DatasetKind("mesh_dir", MeshDir, resolve_mesh_dir, read, input_files, key_extra)
