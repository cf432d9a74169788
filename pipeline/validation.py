"""One vocabulary for parameter constraints and one wording for every bad value.

Constraints are declared the pydantic way, beside the value they constrain: ``Field(ge=1)``, ``Literal[...]``,
``min_length``, on a stage's ``Params`` (a pydantic model), on a config (``config_dataclass``, a frozen pydantic
dataclass) or on an op's scalar argument (``check(name, value, constraint)``). Whatever refuses a value, the user
reads one line in one form, rendered by ``describe`` from pydantic's error data:

    NAME must be >= 1; got 0
    NAME must be one of 'a', 'b'; got 'c'
    NAME must be a tuple of at least 1 items; got ()

Cross-field rules are pydantic model validators that raise ``Invalid(name, expected, value)``, which renders the
same way. ``Int`` and ``Float`` are the strict scalar types of configs and ops: an int is an int (numpy's included),
never a bool, a float or a string; a float is an int or a float (numpy's included), never a bool or a string.
"""
from __future__ import annotations

import functools
from collections.abc import Callable, Mapping, Sequence
from typing import Annotated, Any, TypeVar

import numpy as np
from annotated_types import Ge, Gt, Interval
from pydantic import AllowInfNan, BeforeValidator, ConfigDict, Strict, TypeAdapter, ValidationError
from pydantic.dataclasses import dataclass as pydantic_dataclass

__all__ = ["Count", "Float", "Int", "Invalid", "NonNegativeFloat", "NonNegativeInt", "PositiveFloat", "SEED_MAX",
           "check", "config_dataclass", "describe", "describe_error", "int_in"]

# The largest seed every consumer holds: torch.manual_seed takes 64-bit values, numpy any, and a seed plus a small
# offset (experiments' base + i) must still fit a signed 64-bit int.
SEED_MAX = 2**63 - 1


def _plain_int(value: Any) -> Any:
    # numpy ints (ids and sizes read from arrays) are ints to the user; pydantic's strict int refuses them.
    return int(value) if isinstance(value, np.integer) else value


Int = Annotated[int, Strict(), BeforeValidator(_plain_int)]
Float = Annotated[float, Strict()]
# The scalar constraints ops check most; hashable, so ``check`` builds each one's validator once.
Count = Annotated[Int, Ge(1)]
NonNegativeInt = Annotated[Int, Ge(0)]
PositiveFloat = Annotated[Float, Gt(0), AllowInfNan(False)]
NonNegativeFloat = Annotated[Float, Ge(0), AllowInfNan(False)]


@functools.lru_cache(maxsize=512)
def int_in(low: int, high: int) -> Any:
    """The constraint "an int in [low, high]", for bounds known only at call time (k <= N). Cached, because building
    and hashing a fresh ``Annotated`` costs more than the check it keys."""
    return Annotated[Int, Interval(ge=low, le=high)]


class Invalid(ValueError):
    """A value refused by a rule that spans fields (a model validator): renders as ``NAME must be EXPECTED; got
    VALUE``, NAME under the same prefix as a single field's error."""

    def __init__(self, name: str, expected: str, value: Any):
        super().__init__(f"{name} must be {expected}; got {value!r}")
        self.name, self.expected, self.value = name, expected, value


def _choices(expected: str) -> str:
    # pydantic words a Literal's choices "'a', 'b' or 'c'"; ours list them alike: "'a', 'b', 'c'"
    head, sep, last = expected.rpartition(" or ")
    return f"{head}, {last}" if sep else expected


def _number(bound: Any) -> str:
    """A bound as declared: pydantic turns a float field's ``gt=0`` into 0.0, which reads as "> 0" here."""
    return repr(int(bound)) if isinstance(bound, float) and bound.is_integer() else repr(bound)


def _expectation(err: Mapping[str, Any]) -> str:
    """What the value should have been, after "must be", for one pydantic error."""
    kind, ctx = err["type"], err.get("ctx") or {}
    bounds = {"greater_than_equal": (">=", "ge"), "greater_than": (">", "gt"), "less_than_equal": ("<=", "le"),
              "less_than": ("<", "lt"), "multiple_of": ("a multiple of", "multiple_of")}
    if kind in bounds:
        word, key = bounds[kind]
        return f"{word} {_number(ctx[key])}"
    if kind in ("too_short", "too_long"):
        limit = ctx["min_length"] if kind == "too_short" else ctx["max_length"]
        return f"a {ctx.get('field_type', 'value').lower()} of at {'least' if kind == 'too_short' else 'most'} " \
               f"{limit} items"
    if kind == "literal_error":
        choices = _choices(ctx["expected"])
        return f"one of {choices}" if ", " in choices else choices
    if kind == "finite_number":
        return "finite"
    if kind == "extra_forbidden":
        return "absent (no such field)"
    kinds = {"int": "an int", "float": "a float", "bool": "a bool", "string": "a str", "tuple": "a tuple",
             "list": "a list", "dict": "a mapping", "none": "None"}
    for prefix, words in kinds.items():
        if kind.startswith(prefix + "_") or kind == prefix + "_type":
            return words
    if kind in ("dataclass_type", "dataclass_exact_type", "model_type", "is_instance_of"):
        return f"a {ctx.get('class_name') or ctx.get('class') or 'value of the declared type'}"
    # anything else (a custom check): pydantic's own words, lower-cased to follow "must be"
    return err["msg"][0].lower() + err["msg"][1:]


def describe_error(errors: Sequence[Mapping[str, Any]], prefix: str = "") -> str:
    """The first refused value of pydantic ``errors`` (``ValidationError.errors()``) as one line ``PREFIXNAME must
    be ...; got VALUE``, NAME the dotted location. The errors pydantic gives for each branch of a union on one value
    are joined into one expectation ("an int or one of 'all'")."""
    first = errors[0]
    loc, value = tuple(first["loc"]), first.get("input")
    error = (first.get("ctx") or {}).get("error")
    if isinstance(error, Invalid):
        name = prefix + ".".join(str(part) for part in (*loc, error.name))
        return f"{name} must be {error.expected}; got {error.value!r}"
    group = [first]
    # a union reports one error per branch, each at the value's location plus the branch's tag
    for other in errors[1:]:
        oloc = tuple(other["loc"])
        if (len(oloc) == len(loc) and loc and oloc[:-1] == loc[:-1] and isinstance(oloc[-1], str)
                and isinstance(loc[-1], str) and other.get("input") is value
                and other["type"] not in {e["type"] for e in group}):
            group.append(other)
    if len(group) > 1:
        loc = loc[:-1]
    name = (prefix + ".".join(str(part) for part in loc)).rstrip(".")
    if first["type"] == "missing":
        # pydantic's input for a missing field is the whole mapping around it, not a value of the field
        return f"{name} must be given"
    if error is not None and first["type"] in ("value_error", "assertion_error"):
        # a validator's own sentence: say where, then its words
        return f"{name}: {error}" if name else str(error)
    expected = " or ".join(dict.fromkeys(_expectation(e) for e in group))
    return f"{name} must be {expected}; got {value!r}"


def describe(exc: ValidationError, prefix: str = "") -> str:
    """``describe_error`` of a ValidationError's errors."""
    return describe_error(exc.errors(include_url=False), prefix)


@functools.lru_cache(maxsize=512)
def _adapter(constraint: Any) -> TypeAdapter:
    # Building an adapter compiles a validator (tens of microseconds); ops check scalars in loops, so build once.
    return TypeAdapter(constraint)


def check(name: str, value: Any, constraint: Any, note: str = "") -> Any:
    """``value`` validated against ``constraint`` (a hashable type such as ``Annotated[Int, Ge(1)]``), for an op's
    scalar argument; else ValueError ``NAME must be ...; got VALUE`` followed by ``note`` (context such as
    " (N = 10)"). Returns the validated value (a plain int for a numpy int, a float for an int under ``Float``)."""
    try:
        return _adapter(constraint).validate_python(value)
    except ValidationError as exc:
        errors = [{**e, "loc": (name, *e["loc"])} for e in exc.errors(include_url=False)]
        raise ValueError(describe_error(errors) + note) from None


T = TypeVar("T")


def config_dataclass(cls: type[T]) -> type[T]:
    """``cls`` as a frozen, strict pydantic dataclass whose construction (``dataclasses.replace`` included) raises
    ValueError ``CLS.NAME must be ...; got VALUE`` instead of pydantic's multi-line report. Constraints are declared
    on the fields (``Field(ge=...)``), cross-field rules as ``model_validator(mode="after")`` raising ``Invalid``.
    It stays a dataclass: ``dataclasses.asdict``, ``fields`` and ``replace`` work, equal configs hash alike."""
    built = pydantic_dataclass(frozen=True, config=ConfigDict(strict=True))(cls)
    init: Callable[..., None] = built.__init__

    @functools.wraps(init)
    def __init__(self, *args: Any, **kwargs: Any) -> None:
        try:
            init(self, *args, **kwargs)
        except ValidationError as exc:
            raise ValueError(describe(exc, prefix=f"{cls.__name__}.")) from None

    built.__init__ = __init__
    return built
