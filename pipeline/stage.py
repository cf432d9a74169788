"""How a stage is declared: name, code version, upstream stages, typed params, declared outputs, compute.

A stage module reads top to bottom: its name, a version literal (bump it when outputs could change), its ``Dep``s,
a frozen pydantic ``Params`` model with defaults, its ``Output`` specs and ``compute(ctx, params) -> Result``.
``compute`` gets everything through the :class:`~pipeline.context.Context` and never touches paths, locks or keys.
"""
from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict

if TYPE_CHECKING:
    from pipeline.context import Context
    from pipeline.datasets import DatasetView


class Params(BaseModel):
    """Base of every stage's parameters: frozen, unknown fields refused, values validated on construction."""

    model_config = ConfigDict(frozen=True, extra="forbid")


class NoParams(Params):
    """For stages without parameters."""


@dataclass(frozen=True)
class Output:
    """One declared array of a stage's store.

    shape: dimension names (letters, which must agree across a store's arrays: all ``N`` are one size) or fixed ints.
    fill: the value unwritten or padded slots hold; index arrays use -1, which is never a valid index.
    chunk_rows: rows per chunk along the first axis (None: one chunk of up to 2**16 rows).
    chunks: a chunk size per axis (None entries: the whole axis), overriding ``chunk_rows``.
    """

    name: str
    shape: tuple[str | int, ...]
    dtype: str
    fill: int | float = 0
    chunk_rows: int | None = None
    chunks: tuple[int | None, ...] | None = None


@dataclass(frozen=True)
class Result:
    """What ``compute`` returns: exactly the declared arrays, plus JSON-able attributes for the store."""

    arrays: Mapping[str, np.ndarray]
    attrs: Mapping[str, Any] = field(default_factory=dict)


MemberSelector = Callable[["DatasetView", str | None], Sequence[str]]


@dataclass(frozen=True)
class Dep:
    """An upstream stage. ``members`` maps (dataset, this unit's member) to the upstream members it reads; by default
    the same member for a per-member stage, every unit of the upstream stage for a global one. ``alias`` is the name
    ``ctx.load`` knows it by (default: the stage name)."""

    stage: str
    alias: str | None = None
    members: MemberSelector | None = None

    @property
    def name(self) -> str:
        return self.alias or self.stage


@dataclass(frozen=True)
class Stage:
    """A declared stage.

    scope: ``member`` (one unit per member the stage applies to) or ``global`` (one unit per dataset).
    applies: which members of a dataset get a unit (per-member stages; default all).
    input_files: files whose content decides the result (their checksums enter the key), e.g. a source's text files:
        a sequence of paths, keyed by file name, or a mapping label -> path where names can repeat. Labels, not
        paths, enter the key, so moving a dataset folder keeps its cache.
    key_extra: other JSON that decides the result, e.g. a member's manifest entry.
    inspector: what ``inspect STAGE`` shows instead of the store listing: called as
        ``inspector(workspace, dataset=..., member=... or None, params=..., out=folder or None)``, returns the text to
        print (it may write files, e.g. tables and figures, and say where).
    """

    name: str
    version: int
    compute: Callable[["Context", Any], Result]
    outputs: tuple[Output, ...]
    params: type[Params] = NoParams
    deps: tuple[Dep, ...] = ()
    scope: Literal["member", "global"] = "member"
    applies: Callable[["DatasetView", str], bool] | None = None
    input_files: Callable[["DatasetView", str | None, Any], Sequence[Path] | Mapping[str, Path]] | None = None
    key_extra: Callable[["DatasetView", str | None, Any], Any] | None = None
    inspector: Callable[..., str] | None = None
    description: str = ""

    def output(self, name: str) -> Output:
        for out in self.outputs:
            if out.name == name:
                return out
        raise KeyError(f"stage {self.name!r} declares no output {name!r}")


@dataclass(frozen=True)
class Pipeline:
    """The stages of one domain, in any order (the graph sorts them), and how its datasets resolve.

    resolve_dataset: (manifest dataset entry, name) -> DatasetView.
    """

    stages: tuple[Stage, ...]
    resolve_dataset: Callable[[Any, str], "DatasetView"]
    dataset_kinds: Mapping[str, type[BaseModel]]

    def stage(self, name: str) -> Stage:
        for stage in self.stages:
            if stage.name == name:
                return stage
        raise KeyError(name)

    @property
    def stage_names(self) -> list[str]:
        return [s.name for s in self.stages]
