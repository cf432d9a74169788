"""Stage parameters as a plan sees them: each stage's validated Params under a selection's overrides, and the
values derived from consumers' settings.

``derive``, declared on a ``Dep`` (``pipeline.stage.Derived``), names upstream parameters that follow from the
consumer's. Consumers are settled first, so a derived value can decide a further upstream's; the value then holds
for every unit of the upstream stage, and a given value that differs is a SetupError naming both sides. A bound
(``at_least``) only checks a value, except that a parameter left unset (None, not given) takes the largest bound
asked.
"""
from __future__ import annotations

import difflib
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from pydantic import ValidationError

from pipeline.errors import SetupError
from pipeline.stage import Dep, Pipeline, Stage


def did_you_mean(word: str, choices: Iterable[str]) -> str:
    close = difflib.get_close_matches(word, list(choices), n=1)
    return f" (did you mean {close[0]!r}?)" if close else ""


def build_params(pipeline: Pipeline, overrides: Mapping[str, Mapping[str, Any]]) -> dict[str, Any]:
    """Each stage's validated Params, defaults updated by ``overrides`` (stage -> field -> value)."""
    names = pipeline.stage_names
    for stage_name in overrides:
        if stage_name not in names:
            raise SetupError(f"-p {stage_name}.…: unknown stage {stage_name!r}{did_you_mean(stage_name, names)}")
    params = {}
    for stage in pipeline.stages:
        given = dict(overrides.get(stage.name, {}))
        fields = stage.params.model_fields
        for field_name in given:
            if field_name in stage.retired_params:
                moved = stage.retired_params[field_name].moved_to
                raise SetupError(f"-p {stage.name}.{field_name}: stage {stage.name!r} no longer takes {field_name!r}"
                                 + (f"; set {moved} instead" if moved else ""))
            if field_name not in fields:
                hint = did_you_mean(field_name, fields) or f" (it has {', '.join(sorted(fields)) or 'none'})"
                raise SetupError(f"-p {stage.name}.{field_name}: unknown parameter of stage {stage.name!r}{hint}")
        try:
            params[stage.name] = stage.params(**given)
        except ValidationError as exc:
            from pipeline.validation import describe

            field = exc.errors()[0]["loc"][:1]
            given_as = f"{stage.name}.{field[0]}={given[field[0]]!r}" if field and field[0] in given else stage.name
            raise SetupError(f"-p {given_as}: {describe(exc, prefix=f'{stage.name}.')}") from None
    return params


def merge_params(base: Mapping[str, Mapping[str, Any]], over: Mapping[str, Mapping[str, Any]]) -> dict:
    """``over`` on top of ``base`` per stage and field (stage -> field -> value); neither is changed."""
    merged = {stage: dict(values) for stage, values in base.items()}
    for stage, values in over.items():
        merged.setdefault(stage, {}).update(values)
    return merged


@dataclass(frozen=True)
class _Ask:
    """What one consumer asks of an upstream parameter: exactly ``value``, or at least it. ``by``: the consumer's
    settings it follows from (``train.profile=cpu``)."""

    value: Any
    at_least: bool
    by: str

    def need(self, stage: str, param: str) -> str:
        return f"{stage}.{param}{' >= ' if self.at_least else '='}{self.value}"


def derive_params(stages: Sequence[Stage], params: dict[str, Any], given: Mapping[str, Mapping[str, Any]],
                  given_as: Callable[[str, str], str],
                  reads: Callable[[Stage, Dep], bool],
                  read_from: Callable[[Stage, str], tuple[str, Any] | None] | None = None
                  ) -> dict[str, dict[str, str]]:
    """Apply every Dep's ``derive`` to ``params`` (stage -> Params, replaced in place) and return stage -> param ->
    the consumer settings each derived value follows from.

    stages: in dependency order; they are settled consumers first, so a derived value can decide a further
    upstream's. given: the values set by ``-p`` or a manifest (stage -> field -> value), which a derived value must
    equal; ``given_as(stage, field)`` names one in an error. reads(consumer, dep): whether the consumer's units read
    any unit of ``dep.stage`` in this dataset (a derivation binds only then). read_from(consumer, stage): (the
    other dataset whose units of ``stage`` the consumer reads, ``stage``'s params there), or None where it reads
    this dataset's or none: a rule's ``STAGE.FIELD`` is that field where the consumer reads STAGE.
    """
    by_name = {s.name: s for s in stages}
    asks: dict[str, dict[str, list[_Ask]]] = {}
    derived: dict[str, dict[str, str]] = {}
    referenced: dict[str, str] = {}  # stage -> a consumer whose derivation read one of its fields

    def field_of(consumer: str, name: str) -> tuple[str, str]:
        owner, _, field = name.rpartition(".")
        if owner and owner not in by_name:
            raise SetupError(f"stage {consumer!r} derives from {name!r}, which names no stage")
        if owner and owner != consumer:
            referenced.setdefault(owner, consumer)
        return owner or consumer, field

    for stage in reversed(stages):
        if stage.name in asks:
            if stage.name in referenced:
                raise SetupError(f"stage {referenced[stage.name]!r} derives from the parameters of stage "
                                 f"{stage.name!r}, which are themselves derived")
            derived[stage.name] = _settle(stage, params, asks[stage.name], given.get(stage.name, {}), given_as)
        for dep in stage.deps:
            if not dep.derive or not reads(stage, dep):
                continue
            for rule in dep.derive:
                if rule.param not in by_name[dep.stage].params.model_fields:
                    raise SetupError(f"stage {stage.name!r} derives {dep.stage}.{rule.param}, which is no parameter "
                                     f"of stage {dep.stage!r}")
                fields = [field_of(stage.name, f) for f in rule.of]
                there = [read_from(stage, owner) if read_from is not None and owner != stage.name else None
                         for owner, _ in fields]
                values = [getattr(params[owner] if other is None else other[1], f)
                          for (owner, f), other in zip(fields, there)]
                value = rule.value(*values)
                if value is None:
                    continue
                ours = derived.get(stage.name, {})
                # an unset optional setting (None) decides nothing, so it is not named
                named = [(field, v, other) for field, v, other in zip(fields, values, there) if v is not None]
                by = ", ".join(("" if other is None else f"dataset {other[0]!r} ") + f"{owner}.{f}={v}"
                               + (f" (from {ours[f]})" if owner == stage.name and f in ours else "")
                               for (owner, f), v, other in named)
                asks.setdefault(dep.stage, {}).setdefault(rule.param, []).append(_Ask(value, rule.at_least, by))
    return derived


def _settle(stage: Stage, params: dict[str, Any], asks: Mapping[str, list[_Ask]], given: Mapping[str, Any],
            given_as: Callable[[str, str], str]) -> dict[str, str]:
    """Give ``stage`` the exact values its consumers ask, check their bounds, then give a parameter left unset
    (None, not given) that is only bounded the largest bound asked; param -> what it follows from."""
    exact: dict[str, _Ask] = {}
    for param, asked in asks.items():
        for ask in (a for a in asked if not a.at_least):
            first = exact.setdefault(param, ask)
            if ask.value != first.value:
                raise SetupError(f"{first.by}, which needs {first.need(stage.name, param)}, conflicts with {ask.by}, "
                                 f"which needs {ask.need(stage.name, param)}")
        if param in exact and param in given and getattr(params[stage.name], param) != exact[param].value:
            raise SetupError(f"{given_as(stage.name, param)} conflicts with {exact[param].by}, which needs "
                             f"{exact[param].need(stage.name, param)}")
    _apply(stage, params, given, exact)
    # as small as its readers allow: a parameter left None takes the largest bound, which meets every bound
    filled = {param: max((a for a in asked if a.at_least), key=lambda a: a.value)
              for param, asked in asks.items()
              if param not in exact and param not in given and getattr(params[stage.name], param) is None
              and any(a.at_least for a in asked)}
    for param, asked in asks.items():
        value = getattr(params[stage.name], param)
        for ask in (a for a in asked if a.at_least and param not in filled):
            if value is not None and value >= ask.value:
                continue
            if param in exact:
                setting = f"{stage.name}.{param}={value} (from {exact[param].by})"
            elif param in given:
                setting = given_as(stage.name, param)
            else:
                setting = f"{stage.name}.{param}={value} (its default)"
            raise SetupError(f"{setting} conflicts with {ask.by}, which needs {ask.need(stage.name, param)}")
    if filled:
        _apply(stage, params, given, {**exact, **filled})
    return {param: ask.by for param, ask in {**exact, **filled}.items()}


def _apply(stage: Stage, params: dict[str, Any], given: Mapping[str, Any], asked: Mapping[str, _Ask]) -> None:
    """Rebuild ``stage``'s params from the given values and the asked ones (validated: a SetupError naming the
    consumer a refused value follows from)."""
    if not asked:
        return
    values = {param: ask.value for param, ask in asked.items()}
    try:
        params[stage.name] = stage.params(**{**given, **values})
    except ValidationError as exc:
        err = exc.errors()[0]
        param = str(err["loc"][0]) if err["loc"] else next(iter(values))
        cause = f" (from {asked[param].by})" if param in asked else ""
        raise SetupError(f"{stage.name}.{param}={err.get('input')}{cause}: {err['msg']}") from None
