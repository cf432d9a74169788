"""How a stage is declared: name, code version, upstream stages, typed params, declared outputs, compute.

A stage module reads top to bottom: its name, a version literal (bump it when outputs could change), its ``Dep``s,
a frozen pydantic ``Params`` model with defaults, its ``Output`` specs and ``compute(ctx, params) -> Result``.
``compute`` gets everything through the :class:`~pipeline.context.Context` and never touches paths, locks or keys.
"""
from __future__ import annotations

import dataclasses
import types
import typing
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

from pipeline.errors import SetupError

if TYPE_CHECKING:
    from pipeline.context import Context
    from pipeline.datasets import DatasetView


class Params(BaseModel):
    """Base of every stage's parameters: frozen, unknown fields refused, values validated on construction, strictly:
    an int field takes an int, never ``true``, ``1.0`` or ``"1"`` (a float field takes an int too)."""

    model_config = ConfigDict(frozen=True, extra="forbid", strict=True)

    @model_validator(mode="before")
    @classmethod
    def _lists_as_tuples(cls, data: Any) -> Any:
        # -p and manifest values are YAML, whose sequences are lists; strict mode takes only a tuple for a tuple field
        if not isinstance(data, dict):
            return data
        return {name: tuple(value) if isinstance(value, list) and name in cls.model_fields
                and _takes_tuple(cls.model_fields[name].annotation) else value
                for name, value in data.items()}


    def key_json(self) -> dict[str, Any]:
        """The params as they enter a key (JSON types): every field, except an ``added_field`` at its default."""
        unset = {name for name, info in type(self).model_fields.items()
                 if (info.json_schema_extra or {}).get(_KEYED_WHEN_SET) and getattr(self, name) == info.default}
        return self.model_dump(mode="json", exclude=unset)


_KEYED_WHEN_SET = "keyed_when_set"


def added_field(default: Any, **kwargs: Any) -> Any:
    """A field added to a stage whose stores exist: ``pydantic.Field(default, **kwargs)`` that enters the key only
    when its value differs from ``default``, so every store keyed before the field existed keeps its key (and the
    default must mean what the stage did before). Set to another value it is keyed like any field."""
    return Field(default, json_schema_extra={_KEYED_WHEN_SET: True}, **kwargs)


def _takes_tuple(annotation: Any) -> bool:
    """Whether a field's type is a tuple or a union holding one (``tuple[str, ...] | None``)."""
    if typing.get_origin(annotation) is tuple:
        return True
    return any(typing.get_origin(arg) is tuple for arg in typing.get_args(annotation)
               if typing.get_origin(annotation) in (typing.Union, types.UnionType))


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
ParamsMemberSelector = Callable[["DatasetView", str | None, Any], Sequence[str]]


@dataclass(frozen=True)
class Derived:
    """An upstream parameter that follows from the consumer's: ``value(*the consumer's values of the fields in of)`` is
    what the upstream's ``param`` must be, or, with ``at_least``, its lower bound; None: nothing follows from them.

    The plan applies an exact value to every unit of the upstream stage in the dataset (another consumer of the same
    stores reads them at that value too); a given value (``-p`` or a manifest's params) that differs, a bound the
    upstream's value misses, and two consumers asking different values are refused when the plan is made. An
    upstream parameter that is None by default and not given takes the largest bound asked of it: as small as its
    readers allow (e.g. how many of each global draw's ids to store).

    A name in ``of`` may be ``STAGE.FIELD``: that field of another stage, which nothing may derive, as it is set in the
    dataset whose units of STAGE the consumer reads (its Dep on STAGE's ``dataset``; this dataset where it reads this
    dataset's or has no Dep on STAGE). E.g. a predictor sizes its inputs by the profile of the trainer whose network
    it reads, another dataset's included, so a network it cannot read is refused by the plan.
    """

    param: str
    of: tuple[str, ...]
    value: Callable[..., Any]
    at_least: bool = False


@dataclass(frozen=True)
class Dep:
    """An upstream stage. ``members`` maps (dataset, this unit's member) to the upstream members it reads; by default
    the same member for a per-member stage, every unit of the upstream stage for a global one. ``alias`` is the name
    ``ctx.load`` knows it by (default: the stage name).

    select: like ``members``, also given this stage's (settled) params: ``select(dataset, member, params)``, for a
        stage whose params decide which upstream members it reads (e.g. a training subset); the plan, the closure
        and the key then hold only those. Give ``members`` or ``select``, not both.
    derive: upstream parameters that follow from this stage's (``Derived``), so a user sets the consumer's alone.
    keyed_by: (this stage's params) -> the upstream parameters that decide what it reads of the upstream's stores;
        None: all of them. This unit's key then carries, for that upstream, the key the upstream unit would have
        with every other parameter at its default: changing one it does not read reruns the upstream but reuses
        this unit, and where the others are at their defaults it is the upstream unit's own key, so stores keyed
        before the declaration stay valid. (Naming parameters rather than arrays keeps it one declaration, in the
        consumer, next to the code that reads.)
    when: (this stage's params) -> whether this stage reads the upstream at all; None: always. Where it is false
        the Dep is absent, as if undeclared: no upstream units read, no entry in the key, no derivation, so adding
        a conditional Dep leaves the keys of the units that do not take it unchanged.
    dataset: (this stage's params) -> the dataset whose units of the upstream stage this Dep reads; None (or no
        callable): this unit's own. The other dataset's units are planned with its own manifest entry under the
        same command-line parameters, so, e.g., a test dataset's predictions read a network trained on another
        dataset and are keyed by that network and the test side's own stores.
    """

    stage: str
    alias: str | None = None
    members: MemberSelector | None = None
    select: ParamsMemberSelector | None = None
    derive: tuple[Derived, ...] = ()
    keyed_by: Callable[[Any], Sequence[str]] | None = None
    when: Callable[[Any], bool] | None = None
    dataset: Callable[[Any], str | None] | None = None

    def __post_init__(self) -> None:
        if self.members is not None and self.select is not None:
            raise SetupError(f"dependency on {self.stage!r}: give members or select, not both")

    @property
    def name(self) -> str:
        return self.alias or self.stage


@dataclass(frozen=True)
class Retired:
    """A parameter a stage no longer takes: the ``value`` its keys carried, and ``moved_to`` (``STAGE.PARAM``) where
    it is set now, if anywhere."""

    value: Any
    moved_to: str | None = None


@dataclass(frozen=True)
class Stage:
    """A declared stage.

    scope: ``member`` (one unit per member the stage applies to) or ``global`` (one unit per dataset).
    applies: which members of a dataset get a unit (default all); for a global stage, called with member None,
        whether the dataset gets its one unit.
    enabled: (dataset, this stage's params) -> whether the dataset has any unit of this stage (default: it has);
        e.g. no predictions where no network can be had. It may read only parameters that nothing derives.
    in_dataset: (dataset, this stage's params) -> the params as they apply in that dataset, applied before anything
        else reads them, so two spellings of one setting share a key (e.g. a model named by the dataset's own name
        is the dataset's own model).
    input_files: files whose content decides the result (their checksums enter the key), e.g. a source's text files:
        a sequence of paths, keyed by file name, or a mapping label -> path where names can repeat. Labels, not
        paths, enter the key, so moving a dataset folder keeps its cache.
    key_extra: other JSON that decides the result, e.g. a member's manifest entry.
    inspector: what ``inspect STAGE`` shows instead of the store listing: called as
        ``inspector(workspace, dataset=..., member=... or None, params=..., out=folder or None, scheduler=...,
        workers=... or None)``, returns the text to print (it may write files, e.g. tables and figures, and say
        where); what it computes runs on ``scheduler`` with ``workers``, as ``normals run``'s units would.
    provides: the kinds of store this stage's stores are (names of contracts the domain defines, e.g. rows of
        normals), so stages that read a kind need not name their providers.
    reads: kinds this stage reads from every stage that provides them (itself excepted). The Pipeline turns each
        into one ordinary Dep per provider, known by the provider's name, that reads the provider's unit of the same
        member, or none where the provider has no unit for it; ``ctx.load_kind(kind)`` returns those stores.
    reads_from: (this stage's params, a provider's name) -> whether this stage reads that provider's stores of the
        kinds in ``reads`` (None: every provider's); where false the provider's Dep is absent, as a ``when`` that
        does not hold (e.g. a consumer of some rows only, which should not make a costly provider compute).
    on_demand: the stage's units are only those some consumer's unit reads (through a Dep whose ``when`` holds):
        of the members ``applies`` admits, a plan holds none that nobody asks for, so nothing computes them (e.g. a
        costly per-member input that only some settings of a consumer use).
    retired_params: parameters the stage no longer takes (name -> ``Retired``: the value every key made before its
        removal carried, its last default, and where it went): they enter the key's params as constants, so moving
        a parameter to another stage keeps the stores keyed before valid, and ``-p`` of one names its new place. A
        retired name cannot also be a parameter.
    """

    name: str
    version: int
    compute: Callable[["Context", Any], Result]
    outputs: tuple[Output, ...]
    params: type[Params] = NoParams
    deps: tuple[Dep, ...] = ()
    scope: Literal["member", "global"] = "member"
    applies: Callable[["DatasetView", str], bool] | None = None
    enabled: Callable[["DatasetView", Any], bool] | None = None
    in_dataset: Callable[["DatasetView", Any], Any] | None = None
    input_files: Callable[["DatasetView", str | None, Any], Sequence[Path] | Mapping[str, Path]] | None = None
    key_extra: Callable[["DatasetView", str | None, Any], Any] | None = None
    inspector: Callable[..., str] | None = None
    description: str = ""
    provides: tuple[str, ...] = ()
    reads: tuple[str, ...] = ()
    on_demand: bool = False
    retired_params: Mapping[str, Retired] = field(default_factory=dict)
    reads_from: Callable[[Any, str], bool] | None = None

    def __post_init__(self) -> None:
        clash = sorted(set(self.retired_params) & set(self.params.model_fields))
        if clash:
            raise SetupError(f"stage {self.name!r}: {clash[0]!r} is both a parameter and a retired parameter")

    @property
    def retired_values(self) -> dict[str, Any]:
        """name -> value of each retired parameter, as it enters the key."""
        return {name: retired.value for name, retired in self.retired_params.items()}

    def output(self, name: str) -> Output:
        for out in self.outputs:
            if out.name == name:
                return out
        raise KeyError(f"stage {self.name!r} declares no output {name!r}")


@dataclass(frozen=True)
class RunSummary:
    """A domain's account of a finished run: ``text`` for the screen (e.g. a results table), ``files`` it wrote
    (tables, figures), ``data`` the same results as JSON for ``run --json``."""

    text: str
    files: tuple[Path, ...] = ()
    data: Mapping[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class ProvidedMembers:
    """The members a reader of a kind reads of one provider: the same member where the provider has a unit for it
    (none where it has not), every unit of the provider for a global reader, the one unit of a global provider."""

    scope: Literal["member", "global"]
    applies: Callable[["DatasetView", str], bool] | None

    def __call__(self, view: "DatasetView", member: str | None) -> list[str | None]:
        if self.scope == "global":
            return [None] if self.applies is None or self.applies(view, None) else []
        if member is None:
            return sorted(m for m in view.members if self.applies is None or self.applies(view, m))
        return [member] if self.applies is None or self.applies(view, member) else []


@dataclass(frozen=True)
class _ReadsProvider:
    """The ``when`` of a kind's Dep on ``provider``: the reader's ``reads_from(params, provider)``."""

    reads_from: Callable[[Any, str], bool]
    provider: str

    def __call__(self, params: Any) -> bool:
        return self.reads_from(params, self.provider)


@dataclass(frozen=True)
class Pipeline:
    """The stages of one domain, in any order (the graph sorts them), and how its datasets resolve.

    resolve_dataset: (manifest dataset entry, name) -> DatasetView.
    summarise: what ``run`` shows once its units are done, the domain's result rather than the units':
        ``summarise(workspace, plan, params) -> RunSummary`` (called after a run of ``plan``, a list of PlanItems,
        without failures; ``params`` the run's overrides).
    results: the stages whose stores are the domain's results, costly and small (a trained model, its tables):
        what ``gc --results`` keeps and a committed remote carries.
    """

    stages: tuple[Stage, ...]
    resolve_dataset: Callable[[Any, str], "DatasetView"]
    dataset_kinds: Mapping[str, type[BaseModel]]
    summarise: Callable[[Any, list[Any], Mapping[str, Mapping[str, Any]]], "RunSummary"] | None = None
    results: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        object.__setattr__(self, "stages", tuple(self._with_kind_deps(stage) for stage in self.stages))

    def providers(self, kind: str, reader: str | None = None) -> list[str]:
        """The stages that provide ``kind``, in declaration order; ``reader`` (a stage reading it) left out."""
        return [s.name for s in self.stages if kind in s.provides and s.name != reader]

    def _with_kind_deps(self, stage: Stage) -> Stage:
        """``stage`` with one Dep per provider of each kind it reads. The Deps are rebuilt from ``reads`` every time,
        so a Pipeline made from another's stages (``dataclasses.replace`` with a stage added) has exactly its own
        providers."""
        if not stage.reads:
            return stage
        declared = tuple(d for d in stage.deps if not isinstance(d.members, ProvidedMembers))
        taken = {d.name for d in declared}
        added: list[Dep] = []
        for kind in stage.reads:
            for name in self.providers(kind, stage.name):
                if name in {d.name for d in added}:
                    continue
                if name in taken:
                    raise SetupError(f"stage {stage.name!r} reads kind {kind!r} from stage {name!r} and also declares "
                                     f"a dependency named {name!r}")
                provider = next(s for s in self.stages if s.name == name)
                when = None if stage.reads_from is None else _ReadsProvider(stage.reads_from, name)
                added.append(Dep(name, members=ProvidedMembers(provider.scope, provider.applies), when=when))
        return dataclasses.replace(stage, deps=declared + tuple(added))

    def check_params(self, params: Mapping[str, Mapping[str, Any]], where: str) -> None:
        """SetupError ``WHERE: PROBLEM`` for the first unknown stage, unknown or retired parameter or refused value
        of ``params`` (stage -> field -> value), e.g. a datasets file's ``params``, so that its fault is reported as
        that file's rather than as a ``-p`` the user never gave."""
        from pydantic import ValidationError

        from pipeline.validation import describe

        for stage_name, values in params.items():
            if stage_name not in self.stage_names:
                raise SetupError(f"{where}: unknown stage {stage_name!r} (stages: {', '.join(self.stage_names)})")
            stage = self.stage(stage_name)
            for name in values:
                if name not in stage.params.model_fields:
                    known = ", ".join(sorted(stage.params.model_fields)) or "none"
                    raise SetupError(f"{where}: {stage_name}.{name} is no parameter of stage {stage_name!r} "
                                     f"(it has {known})")
            try:
                stage.params(**values)
            except ValidationError as exc:
                raise SetupError(f"{where}: {describe(exc, prefix=f'{stage_name}.')}") from None

    def stage(self, name: str) -> Stage:
        for stage in self.stages:
            if stage.name == name:
                return stage
        raise KeyError(name)

    @property
    def stage_names(self) -> list[str]:
        return [s.name for s in self.stages]
