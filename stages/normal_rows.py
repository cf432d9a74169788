"""The ``normal_rows`` contract: what a stage that estimates or orients normals gives the evaluation and the tables.

A provider stage declares ``provides=(KIND,)`` and its one array ``OUTPUT``: normals (M,P,3) f32, row m a method's
normals at the shape's P evaluation points (``source.pidx`` order). ``rows_result`` adds the rows' identities to the
store's attrs: ``rows`` (M JSON dicts, ``Row.to_json``) and ``methods`` (M labels rendered from them, the tables' row
names). A consumer declares ``reads=(KIND,)``, reads ``ctx.load_kind(KIND)`` and ``rows_of(store)``: it learns
which stages provide rows from the pipeline, never from a list or from the labels' text.

A row's identity (docs/method.md §5, §6):

- family: how the unoriented normals are estimated: ``pca``, ``jet``, ``network``, ``imported``, or a new
  provider's own.
- params: the family's parameters that tell its rows apart (``{"k": 112}``).
- train: for ``network`` rows, the label of the ``train`` unit the weights come from (``Ours(N) [quick]``).
- name: for ``imported`` rows the tool's method name; a family without a label template is shown by it.
- orientation: ``none``, or how the row was oriented (``mst``, ``neural_gf``); ``source`` is then the identity of
  the unoriented row it was oriented from.

Selectors (``orient.sources``) pick rows by identity: ``FAMILY`` or ``FAMILY:PARAM=VALUE[,PARAM=VALUE]``, e.g.
``pca:k=112``, ``network``.
"""
from __future__ import annotations

import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from pipeline.stage import Output, Result

KIND = "normal_rows"
OUTPUT = Output("normals", ("M", "P", 3), "float32", chunks=(1, None, None))
ORIENTATIONS = ("none", "mst", "neural_gf")
# what an oriented row's label appends to its source row's label
ORIENTATION_SUFFIX = {"mst": "MST", "neural_gf": "NGF-sign"}
# families whose label is rendered from their params
LABEL_TEMPLATES = {"pca": "PCA (k={k})", "jet": "Jet (k={k})"}


@dataclass(frozen=True)
class Row:
    """The identity of one row of a ``normal_rows`` store (see the module docstring)."""

    family: str
    params: Mapping[str, Any] = field(default_factory=dict)
    train: str | None = None
    name: str | None = None
    orientation: str = "none"
    source: Row | None = None

    def __post_init__(self) -> None:
        if self.orientation not in ORIENTATIONS:
            raise ValueError(f"row orientation must be one of {', '.join(ORIENTATIONS)}; got {self.orientation!r}")
        if (self.orientation == "none") != (self.source is None):
            raise ValueError("an oriented row names its source row, and only an oriented row does")

    @property
    def oriented(self) -> bool:
        return self.orientation != "none"

    @property
    def label(self) -> str:
        """The table row name: ``PCA (k=112)``, ``Ours(N) [quick]``, ``PCA (k=112) + MST``, an imported name."""
        if self.source is not None:
            return f"{self.source.label} + {ORIENTATION_SUFFIX[self.orientation]}"
        if self.family in LABEL_TEMPLATES:
            return LABEL_TEMPLATES[self.family].format(**self.params)
        if self.train is not None:
            return self.train
        if self.name is not None:
            return self.name
        shown = ", ".join(f"{k}={v}" for k, v in self.params.items())
        return f"{self.family} ({shown})" if shown else self.family

    def oriented_by(self, orientation: str) -> Row:
        """This unoriented row oriented by ``orientation``."""
        return Row(self.family, self.params, self.train, self.name, orientation, self)

    def to_json(self) -> dict[str, Any]:
        return {"family": self.family, "params": dict(self.params), "train": self.train, "name": self.name,
                "orientation": self.orientation, "source": None if self.source is None else self.source.to_json()}

    @classmethod
    def from_json(cls, data: Mapping[str, Any]) -> Row:
        source = data["source"]
        return cls(data["family"], dict(data["params"]), data["train"], data["name"], data["orientation"],
                   None if source is None else cls.from_json(source))


def rows_result(rows: Sequence[Row], normals: np.ndarray | Sequence[np.ndarray], points: int) -> Result:
    """A provider's Result: normals (M,P,3) f32 (``points`` = P, so M = 0 still has the declared shape) with
    attrs ``rows`` and ``methods``."""
    array = np.asarray(normals, dtype=np.float32).reshape(len(rows), points, 3)
    return Result({OUTPUT.name: array}, {"methods": [r.label for r in rows], "rows": [r.to_json() for r in rows]})


def rows_of(store: Any) -> list[Row]:
    """The identities of a ``normal_rows`` store's rows (or of a store that passes them on, like ``evaluate``)."""
    return [Row.from_json(r) for r in store.attrs["rows"]]


def parse_selector(text: str) -> tuple[str, dict[str, str]]:
    """``FAMILY[:PARAM=VALUE,...]`` -> (family, {param: value text}); ValueError naming the selector if malformed.
    A family is a lower-case name (``pca``), so a row label (``PCA (k=112)``, what a user reading the tables may
    type) is refused rather than matching nothing."""
    family, _, rest = text.partition(":")
    wanted = {}
    for pair in filter(None, rest.split(",")):
        name, eq, value = pair.partition("=")
        if not eq or not name.strip() or not value.strip():
            raise ValueError(f"row selector {text!r}: expected FAMILY or FAMILY:PARAM=VALUE[,PARAM=VALUE]")
        wanted[name.strip()] = value.strip()
    if not re.fullmatch(r"[a-z_][a-z0-9_]*", family.strip()):
        raise ValueError(f"row selector {text!r}: expected FAMILY or FAMILY:PARAM=VALUE[,PARAM=VALUE]")
    return family.strip(), wanted


def parse_selectors(selectors: tuple[str, ...]) -> tuple[str, ...]:
    """``selectors`` unchanged once each parses (``parse_selector``): a stage parameter's validator."""
    for selector in selectors:
        parse_selector(selector)
    return selectors


# family -> the names of the parameters its rows carry, for the families whose rows' values are known only once
# computed; a provider declares its family here (``declare_family``), so that ``orient.sources`` is resolved
# against every family at plan time.
FAMILIES: dict[str, tuple[str, ...]] = {}


def declare_family(family: str, params: Sequence[str] = ()) -> None:
    """Declare that a provider's rows are of ``family`` and carry ``params``."""
    FAMILIES[family] = tuple(params)


def unmatched(selector: str, rows: Sequence[Row], *, values: bool = True) -> str | None:
    """Why ``selector`` selects no row that can exist, in words naming what exists; None when it may select one.

    rows: the unoriented rows known at plan time, values included (a baseline's); every other family of FAMILIES
    is checked by its parameter names only. Refused: a family no row has, a parameter its rows lack, and with
    ``values`` a value none of the known rows holds."""
    import difflib

    family, wanted = parse_selector(selector)
    of_family = [r for r in rows if not r.oriented and r.family == family]
    families = sorted({r.family for r in rows} | set(FAMILIES))
    if not of_family and family not in FAMILIES:
        close = difflib.get_close_matches(family, families, n=1)
        return (f"row selector {selector!r}: no row is of family {family!r}"
                + (f" (did you mean {close[0]!r}?)" if close else f" (families: {', '.join(families)})"))
    names = sorted({name for r in of_family for name in r.params} | set(FAMILIES.get(family, ())))
    unknown = [name for name in wanted if name not in names]
    if unknown:
        return (f"row selector {selector!r}: {family} rows have no parameter {unknown[0]!r}"
                + (f" (they have {', '.join(names)})" if names else " (they have none)"))
    if values and of_family and not any(matches(r, selector) for r in of_family):
        held = ", ".join(":".join([family, ",".join(f"{k}={v}" for k, v in r.params.items())]) for r in of_family)
        return f"row selector {selector!r}: no {family} row has {','.join(f'{k}={v}' for k, v in wanted.items())} " \
               f"(the rows: {held})"
    return None


def matches(row: Row, selector: str) -> bool:
    """Whether the unoriented ``row`` is of the selector's family with the selector's param values."""
    family, wanted = parse_selector(selector)
    return (not row.oriented and row.family == family
            and all(name in row.params and str(row.params[name]) == value for name, value in wanted.items()))
