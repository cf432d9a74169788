"""Dataset kinds of the manifest and how each resolves into the engine's DatasetView.

- ``pcpnet_dir``: a folder of PCPNet files (``X.xyz``, ``X.normals``, ``X.pidx``) and the PCPNet list files naming
  the training shapes and the six test columns.
- ``mesh_dir`` and ``generated``: PCPNet-protocol clouds made by the generator (see ``stages/synth``).

Groups of a view: ``train`` and ``test/<column>`` for the table columns None, 0.12%, 0.6%, 1.2%, Striped, Gradient.
"""
from __future__ import annotations

import os
import re
from pathlib import Path
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

from pipeline.datasets import DatasetView
from pipeline.errors import InputError, SetupError
from pipeline.manifest import ManifestEntry
from stages.pcpnet_io import read_list_file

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


class PcpnetDir(_Entry):
    """A folder in the PCPNet layout. ``root`` may use ``${VAR}``; relative paths are from the manifest file."""

    kind: Literal["pcpnet_dir"]
    root: str
    train: list[str] = Field(default_factory=lambda: ["trainingset_whitenoise.txt"])
    test: dict[Literal[COLUMNS], str] = Field(default_factory=lambda: dict(PCPNET_TEST_LISTS))  # type: ignore[valid-type]
    checksums: dict[str, str] = Field(default_factory=dict)
    hint: str = ""


class MeshDir(_Entry):
    """A folder of the user's meshes (OBJ, OFF, PLY, STL) turned into a PCPNet-protocol benchmark."""

    kind: Literal["mesh_dir"]
    root: str


class Generated(_Entry):
    """A benchmark made by the generator from its procedural shape library."""

    kind: Literal["generated"]


KINDS: dict[str, type[BaseModel]] = {"pcpnet_dir": PcpnetDir, "mesh_dir": MeshDir, "generated": Generated}


def expand_root(entry: ManifestEntry, root: str, hint: str = "") -> Path:
    """``root`` with environment variables expanded and made absolute against the manifest's folder."""

    def substitute(match: re.Match) -> str:
        var = match.group(1) or match.group(2)
        if var not in os.environ or not os.environ[var]:
            raise SetupError(f"{entry.where}: dataset {entry.name!r}: ${var} is not set" + (f"; {hint}" if hint else ""))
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
    missing = [name for _, name in lists if not (root / name).is_file()]
    if missing:
        raise SetupError(f"{entry.where}: dataset {entry.name!r} is incomplete: {root} has no "
                         f"{', '.join(missing)}" + (f"; {model.hint}" if model.hint else ""))
    for group, list_name in lists:
        try:
            names = read_list_file(root / list_name)
        except InputError as exc:
            raise SetupError(str(exc)) from None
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


def resolve_dataset(entry: ManifestEntry, name: str) -> DatasetView:
    """The DatasetView of a manifest entry; errors are one line naming the manifest file and line."""
    kind = entry.model.kind  # type: ignore[attr-defined]
    if kind == "pcpnet_dir":
        return resolve_pcpnet_dir(entry)
    raise SetupError(f"{entry.where}: dataset {name!r}: kind {kind!r} needs the generator, which is not built yet")
