"""What a dataset kind is (``DatasetKind``) and what every kind shares: the entry fields all kinds take and
``${VAR}`` roots. The kinds are registered in ``stages.datasets``."""
from __future__ import annotations

import os
import re
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from pipeline.datasets import DatasetView
from pipeline.errors import SetupError
from pipeline.manifest import ManifestEntry

_ENV = re.compile(r"\$\{(\w+)\}|\$(\w+)")


@dataclass(frozen=True)
class DatasetKind:
    """One kind of dataset a manifest can name: its schema, its resolver and its source reader.

    name: the manifest's ``kind:`` value.
    schema: the pydantic model of an entry (``kind: Literal[name]``, unknown keys refused: subclass ``Entry``);
        the manifest names the file and line of what it refuses.
    resolve: (entry: the validated ManifestEntry) -> DatasetView: its members, groups (``train``, ``test/<column>``)
        and per-member meta, JSON-able, holding ``"kind": name``; SetupError naming the entry for a bad one.
    read: (member, meta: its view's meta, params: the source stage's SourceParams) -> (points (N, 3) float32,
        normals (N, 3) float32 unit, pidx (P,) int32: the evaluation points, as indices into the N points): the
        ``source`` stage's cloud of one member; InputError naming the file for a malformed input.
    input_files: (member, meta) -> the files whose content decides that cloud (their checksums enter its key).
    key_extra: (member, meta) -> JSON besides those files that decides it (None: nothing else).
    """

    name: str
    schema: type[BaseModel]
    resolve: Callable[[ManifestEntry], DatasetView]
    read: Callable[[str, Mapping[str, Any], Any], tuple[np.ndarray, np.ndarray, np.ndarray]]
    input_files: Callable[[str, Mapping[str, Any]], Sequence[Path]] = lambda member, meta: []
    key_extra: Callable[[str, Mapping[str, Any]], Any] = lambda member, meta: None


class Entry(BaseModel):
    """The fields of every kind's entry."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    description: str = ""
    paper_block: Literal["PCPNet", "FamousShape", "SceneNN"] | None = Field(
        None, description="block of the paper's tables whose quoted rows stand beside this dataset's (none: no quotes)")
    imported: dict[str, str] = Field(default_factory=dict,
                                     description="method name -> folder of that method's <shape>.normals files")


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
