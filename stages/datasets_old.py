"""Dataset kinds of the manifest and how each resolves into the engine's DatasetView.

- ``pcpnet_dir``: a folder of PCPNet files (``X.xyz``, ``X.normals``, ``X.pidx``) and list files: ``train`` names the
  training lists (may be empty: a test-only dataset such as FamousShape or SceneNN, predicted by another dataset's
  network, ``params: {predict: {model: NAME}}``); ``test`` maps table columns to list files, any column names in
  the order given (default the six PCPNet columns and lists; SceneNN has Clean and Noise).
- ``mesh_dir`` and ``generated``: PCPNet-protocol clouds made by the generator (see ``stages/synth``). A
  ``mesh_dir`` takes its meshes from ``root`` (every mesh in that folder) and/or ``meshes`` (files, or folders of
  meshes, in place): each is a shape named by its file name without suffix.

Groups of a view: ``train`` (possibly empty) and ``test/<column>``, one per table column (``table_columns``); the
generated kinds have the PCPNet columns None, 0.12%, 0.6%, 1.2%, Striped, Gradient.

Every kind takes ``paper_block``: the block of the paper's tables whose quoted rows the report puts beside this
dataset's (PCPNet, FamousShape or SceneNN; none for a dataset the paper has no numbers for).
"""
from __future__ import annotations

import os
import re
from pathlib import Path
from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field

from pipeline.datasets import DatasetView
from pipeline.errors import InputError, SetupError
from pipeline.manifest import ManifestEntry
from pipeline.validation import SEED_MAX
from stages.formats.pcpnet_io import read_list_file

COLUMNS = ("None", "0.12%", "0.6%", "1.2%", "Striped", "Gradient")
PCPNET_TEST_LISTS = {
    "None": "testset_no_noise.txt",
    "0.12%": "testset_low_noise.txt",
    "0.6%": "testset_med_noise.txt",
    "1.2%": "testset_high_noise.txt",
    "Striped": "testset_vardensity_striped.txt",
    "Gradient": "testset_vardensity_gradient.txt",
}
_ENV = re.compile(r"\$\{(\w+)\}|\$(\w+)")


class _Entry(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    description: str = ""
    paper_block: Literal["PCPNet", "FamousShape", "SceneNN"] | None = Field(
        None, description="block of the paper's tables whose quoted rows stand beside this dataset's (none: no quotes)")
    imported: dict[str, str] = Field(default_factory=dict,
                                     description="method name -> folder of that method's <shape>.normals files")


class PcpnetDir(_Entry):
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


NOISE_COLUMNS = {"None": 0.0, "0.12%": 0.01, "0.6%": 0.05, "1.2%": 0.1}
DENSITY_COLUMNS = {"Striped": "_ddist_minmax_layers", "Gradient": "_ddist_minmax"}


class _GeneratedBase(_Entry):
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


KINDS: dict[str, type[BaseModel]] = {"pcpnet_dir": PcpnetDir, "mesh_dir": MeshDir, "generated": Generated}


def expand_root(entry: ManifestEntry, root: str, hint: str = "") -> Path:
    """``root`` with environment variables expanded and made absolute against the manifest's folder."""

    def substitute(match: re.Match) -> str:
        var = match.group(1) or match.group(2)
        if var not in os.environ or not os.environ[var]:
            raise SetupError(f"{entry.where}: dataset {entry.name!r}: ${var} is not set"
                             + (f"; {hint}" if hint else ""))
        return os.environ[var]

    path = Path(_ENV.sub(substitute, root)).expanduser()
    return path if path.is_absolute() else (entry.base_dir / path).resolve()


def resolve_pcpnet_dir(entry: ManifestEntry) -> DatasetView:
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


MESH_SUFFIXES = (".obj", ".off", ".ply", ".stl")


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
    if path.is_file() and path.suffix.lower() in MESH_SUFFIXES:
        return [path]
    if not path.is_dir():
        raise SetupError(f"{where}: {path} is neither a folder nor a mesh file ({', '.join(MESH_SUFFIXES)})")
    found = [p for p in sorted(path.iterdir()) if p.suffix.lower() in MESH_SUFFIXES]
    if not found:
        raise SetupError(f"{where}: {path} has no mesh files ({', '.join(MESH_SUFFIXES)})")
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


def table_columns(view: DatasetView) -> tuple[str, ...]:
    """The table columns of ``view``, in its order: the names of its ``test/<column>`` groups (the six PCPNet
    columns for a PCPNet-protocol dataset; e.g. Clean and Noise for SceneNN)."""
    return tuple(name.split("/", 1)[1] for name in view.groups if name.startswith("test/"))


def resolve_dataset(entry: ManifestEntry, name: str) -> DatasetView:
    """The DatasetView of a manifest entry; errors are one line naming the manifest file and line."""
    resolvers = {"pcpnet_dir": resolve_pcpnet_dir, "generated": resolve_generated, "mesh_dir": resolve_mesh_dir}
    return resolvers[entry.model.kind](entry)  # type: ignore[attr-defined]
