"""Every declared parameter constraint refuses a value that breaks it, in the one shared wording.

After scikit-learn's ``test_param_validation``: the invalid values are generated from the declarations themselves
(pydantic's field metadata: ge/gt/le/lt bounds, finiteness, Literal choices, min/max length, the declared type), for
every stage's Params in ``stages.app.PIPELINE`` (through ``build_params``, as ``-p`` sees them) and for the network,
loss, train and neural-field configs. No field is listed by hand, so a field added to a stage is covered as it lands.
The expected text is written here, independently of ``pipeline.validation``: ``NAME must be WHAT; got VALUE``.
"""
from __future__ import annotations

import dataclasses
import math
import types
import typing
from typing import Annotated, Any, Literal, Union

import pytest
from annotated_types import Ge, Gt, Le, Lt, MaxLen, MinLen
from pydantic import AllowInfNan, Strict
from pydantic.fields import FieldInfo

from pipeline.errors import SetupError
from pipeline.params import build_params
from pipeline.validation import Count, NonNegativeFloat, PositiveFloat, check, int_in
from stages.app import PIPELINE
from stages.model.config import LossConfig, NetworkConfig
from stages.training.neural_field import NeuralGFConfig
from stages.training.trainer import PROFILES, TrainConfig

CONFIGS = (NetworkConfig, LossConfig, TrainConfig, NeuralGFConfig)
TYPE_WORDS = {int: "an int", float: "a float", bool: "a bool", str: "a str", tuple: "a tuple"}
NOT_A_VALUE = "not-a-value"  # no field's choices or numbers include it


def _number(bound: Any) -> str:
    return repr(int(bound)) if isinstance(bound, float) and bound.is_integer() else repr(bound)


def _choices(choices: tuple) -> str:
    listed = ", ".join(repr(c) for c in choices)
    return f"one of {listed}" if len(choices) > 1 else listed


def _unwrap(annotation: Any, metadata: list) -> tuple[Any, list]:
    """(the bare type, every constraint object) of an annotation with its FieldInfo metadata; None dropped from an
    Optional, Annotated and nested FieldInfo metadata flattened."""
    metadata = list(metadata)
    while True:
        if typing.get_origin(annotation) is Annotated:
            annotation, *extra = typing.get_args(annotation)
            for item in extra:
                metadata += item.metadata if isinstance(item, FieldInfo) else [item]
        elif typing.get_origin(annotation) in (Union, types.UnionType) and type(None) in typing.get_args(annotation):
            rest = [a for a in typing.get_args(annotation) if a is not type(None)]
            annotation = rest[0] if len(rest) == 1 else Union[tuple(rest)]
        else:
            return annotation, metadata


def _type_words(base: Any) -> str | None:
    """What the wording says a value of ``base`` must be, or None for a type the generator does not know."""
    origin = typing.get_origin(base)
    if origin is Literal:
        return _choices(typing.get_args(base))
    if origin in (Union, types.UnionType):
        words = [_type_words(_unwrap(a, [])[0]) for a in typing.get_args(base)]
        return None if None in words else " or ".join(words)
    if origin is tuple:
        return TYPE_WORDS[tuple]
    if dataclasses.is_dataclass(base):
        return f"a {base.__name__}"
    return TYPE_WORDS.get(base)


def _bad_values(annotation: Any, metadata: list, default: Any, strict: bool):
    """(bad value, location suffix, bad part, "must be ..." words) per declared constraint of one field."""
    base, constraints = _unwrap(annotation, metadata)
    number = float if base is float else int
    for c in constraints:
        if isinstance(c, Ge):
            yield number(c.ge) - (0.5 if number is float else 1), f">= {_number(c.ge)}"
        elif isinstance(c, Gt):
            yield number(c.gt), f"> {_number(c.gt)}"
        elif isinstance(c, Le):
            yield number(c.le) + (0.5 if number is float else 1), f"<= {_number(c.le)}"
        elif isinstance(c, Lt):
            yield number(c.lt), f"< {_number(c.lt)}"
        elif isinstance(c, AllowInfNan) and not c.allow_inf_nan:
            yield math.nan, "finite"
        elif isinstance(c, MinLen) and isinstance(default, tuple) and len(default) >= c.min_length - 1:
            yield default[:c.min_length - 1], f"a tuple of at least {c.min_length} items"
        elif isinstance(c, MaxLen) and isinstance(default, tuple) and default:
            yield (default * (c.max_length + 1))[:c.max_length + 1], f"a tuple of at most {c.max_length} items"
    words = _type_words(base)
    if words is not None:
        yield (1 if base is str else NOT_A_VALUE), words
        strict = strict or any(isinstance(c, Strict) and c.strict for c in constraints)
        if strict and base in (int, float):
            yield True, words
        if strict and base is int:
            yield 2.5, words
    if typing.get_origin(base) is tuple and isinstance(default, tuple) and default:
        element = typing.get_args(base)[0]
        for bad, what in _bad_values(element, [], default[0], strict):
            yield _Element(bad, default), what


@dataclasses.dataclass(frozen=True)
class _Element:
    """A bad first element of a tuple field: the tuple is the value given, the element the value reported."""

    bad: Any
    default: tuple

    @property
    def whole(self) -> tuple:
        return (self.bad, *self.default[1:])


def _fields(cls) -> dict[str, FieldInfo]:
    return getattr(cls, "__pydantic_fields__", None) or cls.model_fields


def _default(info: FieldInfo) -> Any:
    return info.default_factory() if info.default_factory is not None else info.default


def _cases(cls, strict: bool):
    for name, info in _fields(cls).items():
        for bad, what in _bad_values(info.annotation, info.metadata, _default(info), strict):
            if isinstance(bad, _Element):
                yield name, bad.whole, ".0", bad.bad, what
            else:
                yield name, bad, "", bad, what


STAGE_CASES = [pytest.param(stage.name, *case, id=f"{stage.name}.{case[0]}={case[1]!r}")
               for stage in PIPELINE.stages for case in _cases(stage.params, strict=False)]
CONFIG_CASES = [pytest.param(cls, *case, id=f"{cls.__name__}.{case[0]}={case[1]!r}")
                for cls in CONFIGS for case in _cases(cls, strict=True)]


def test_the_declarations_yield_cases_of_every_kind():
    whats = [case.values[-1] for case in STAGE_CASES + CONFIG_CASES]
    for start in (">=", ">", "<=", "<", "finite", "a tuple of at least", "one of", "an int", "a float", "a bool"):
        assert any(w.startswith(start) for w in whats), start


@pytest.mark.parametrize("stage, field, value, where, reported, what", STAGE_CASES)
def test_stage_params_refuse_each_declared_violation(stage, field, value, where, reported, what):
    with pytest.raises(SetupError) as caught:
        build_params(PIPELINE, {stage: {field: value}})
    assert str(caught.value) == f"-p {stage}.{field}={value!r}: {stage}.{field}{where} must be {what}; got {reported!r}"


@pytest.mark.parametrize("cls, field, value, where, reported, what", CONFIG_CASES)
def test_configs_refuse_each_declared_violation(cls, field, value, where, reported, what):
    with pytest.raises(ValueError) as caught:
        cls(**{field: value})
    assert str(caught.value) == f"{cls.__name__}.{field}{where} must be {what}; got {reported!r}"


def test_defaults_and_profiles_are_valid():
    params = build_params(PIPELINE, {})
    assert set(params) == set(PIPELINE.stage_names)
    for stage in PIPELINE.stages:
        for profile in typing.get_args(_fields(stage.params).get("profile", FieldInfo(annotation=None)).annotation):
            build_params(PIPELINE, {stage.name: {"profile": profile}})
    configs = [cls() for cls in CONFIGS] + list(PROFILES.values()) + [
        NetworkConfig.tiny(), NeuralGFConfig.paper(), NeuralGFConfig.cpu()]
    for config in configs:
        # rebuilding through dataclasses.replace validates the stored values again
        assert dataclasses.replace(config) == config and hash(dataclasses.replace(config)) == hash(config)


@pytest.mark.parametrize("build, message", [
    (lambda: NetworkConfig.tiny(encode_knn=64), "NetworkConfig.encode_knn must be < patch_points = 64; got 64"),
    (lambda: NetworkConfig.tiny(fusion_width=28),
     "NetworkConfig.fusion_width must be > position_width + code channels = 28; got 28"),
    (lambda: NeuralGFConfig(iterations=10, warmup_iterations=10),
     "NeuralGFConfig.warmup_iterations must be < iterations = 10; got 10"),
])
def test_cross_field_rules_use_the_same_wording(build, message):
    with pytest.raises(ValueError) as caught:
        build()
    assert str(caught.value) == message


@pytest.mark.parametrize("value, constraint, note, message", [
    (0, Count, "", "k must be >= 1; got 0"),
    (True, Count, "", "k must be an int; got True"),
    (2.0, Count, "", "k must be an int; got 2.0"),
    (11, int_in(1, 10), " (N = 10)", "k must be <= 10; got 11 (N = 10)"),
    (-0.5, NonNegativeFloat, "", "k must be >= 0; got -0.5"),
    (math.inf, PositiveFloat, "", "k must be finite; got inf"),
    ("0.1", PositiveFloat, "", "k must be a float; got '0.1'"),
    (0, Literal[-1] | Count, "", "k must be -1 or >= 1; got 0"),
])
def test_op_checks_use_the_same_wording(value, constraint, note, message):
    with pytest.raises(ValueError) as caught:
        check("k", value, constraint, note)
    assert str(caught.value) == message


def test_op_checks_accept_numpy_scalars():
    np = pytest.importorskip("numpy")
    assert check("k", np.int64(3), Count) == 3 and type(check("k", np.int64(3), Count)) is int
    assert check("sigma", np.float32(0.5), PositiveFloat) == 0.5
