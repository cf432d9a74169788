"""The dataset kinds of the manifest, one registry: a manifest entry's ``kind`` -> its ``DatasetKind`` (schema,
resolver, source reader; ``stages/kinds/base.py``).

A new kind is one module that makes a DatasetKind and one ``register`` call. The shipped kinds:

- ``pcpnet_dir`` (``stages/kinds/pcpnet_dir.py``): a folder of PCPNet files (``X.xyz``, ``X.normals``, ``X.pidx``)
  and list files; ``train`` may be empty (a test-only dataset such as FamousShape or SceneNN, predicted by another
  dataset's network, ``params: {predict: {model: NAME}}``), ``test`` maps table columns to list files.
- ``mesh_dir`` and ``generated`` (``stages/kinds/generated.py``): PCPNet-protocol clouds made by the generator (see
  ``stages/synth``) from a user's meshes (``root`` and/or ``meshes``) or from the procedural shape library.

The manifest validates an entry by ``SCHEMAS[kind]``, ``resolve_dataset`` turns it into the engine's DatasetView,
and the ``source`` stage reads, keys and checksums each member by ``kind_of(meta)``.

Groups of a view: ``train`` (possibly empty) and ``test/<column>``, one per table column (``table_columns``); the
generated kinds have the PCPNet columns None, 0.12%, 0.6%, 1.2%, Striped, Gradient.

Every kind takes ``paper_block``: the block of the paper's tables whose quoted rows the report puts beside this
dataset's (PCPNet, FamousShape or SceneNN; none for a dataset the paper has no numbers for).
"""
from __future__ import annotations

from collections.abc import Iterator, Mapping
from typing import Any

from pydantic import BaseModel

from pipeline.datasets import DatasetView
from pipeline.manifest import ManifestEntry
from stages.kinds import generated, pcpnet_dir
from stages.kinds.base import DatasetKind
from stages.kinds.generated import NOISE_COLUMNS
from stages.kinds.pcpnet_dir import PCPNET_TEST_LISTS

__all__ = ["COLUMNS", "KINDS", "NOISE_COLUMNS", "PCPNET_TEST_LISTS", "SCHEMAS", "DatasetKind", "kind_of", "register",
           "resolve_dataset", "table_columns"]

COLUMNS = ("None", "0.12%", "0.6%", "1.2%", "Striped", "Gradient")

KINDS: dict[str, DatasetKind] = {}


def register(kind: DatasetKind) -> DatasetKind:
    """Add ``kind`` to KINDS; ValueError if its name is registered already."""
    if kind.name in KINDS:
        raise ValueError(f"dataset kind {kind.name!r} is registered already")
    KINDS[kind.name] = kind
    return kind


def kind_of(meta: Mapping[str, Any]) -> DatasetKind:
    """The kind of a member from its view's meta (``meta["kind"]``)."""
    return KINDS[meta["kind"]]


class _Schemas(Mapping[str, type[BaseModel]]):
    """kind name -> schema, read from KINDS when used, so a kind registered after import is in it."""

    def __getitem__(self, name: str) -> type[BaseModel]:
        return KINDS[name].schema

    def __iter__(self) -> Iterator[str]:
        return iter(KINDS)

    def __len__(self) -> int:
        return len(KINDS)


# what the engine validates manifest entries by (pipeline.stage.Pipeline.dataset_kinds)
SCHEMAS: Mapping[str, type[BaseModel]] = _Schemas()


def resolve_dataset(entry: ManifestEntry, name: str) -> DatasetView:
    """The DatasetView of a manifest entry; errors are one line naming the manifest file and line."""
    return KINDS[entry.model.kind].resolve(entry)  # type: ignore[attr-defined]


def table_columns(view: DatasetView) -> tuple[str, ...]:
    """The table columns of ``view``, in its order: the names of its ``test/<column>`` groups (the six PCPNet
    columns for a PCPNet-protocol dataset; e.g. Clean and Noise for SceneNN)."""
    return tuple(name.split("/", 1)[1] for name in view.groups if name.startswith("test/"))


register(pcpnet_dir.KIND)
register(generated.MESH_DIR)
register(generated.GENERATED)
