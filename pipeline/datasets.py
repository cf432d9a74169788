"""What the engine knows of a dataset: a name, its shapes, named groups of shapes, and per-shape metadata.

The domain builds a :class:`DatasetView` from its manifest entry; stages use it to decide which shapes they apply
to and where their inputs are.
"""
from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any


@dataclass(frozen=True)
class DatasetView:
    """A resolved dataset.

    shapes: every shape name, in a stable order.
    groups: named subsets of ``shapes`` (e.g. ``train``, ``test/None``).
    meta: per-shape JSON-able data the domain needs (file paths, generator settings).
    entry: the validated manifest entry the view was resolved from.
    """

    name: str
    shapes: tuple[str, ...]
    groups: Mapping[str, tuple[str, ...]] = field(default_factory=dict)
    meta: Mapping[str, Mapping[str, Any]] = field(default_factory=dict)
    entry: Any = None

    def in_group(self, shape: str, prefix: str) -> bool:
        """True if ``shape`` is in group ``prefix`` or in any group named ``prefix/...``."""
        return any(shape in members for name, members in self.groups.items()
                   if name == prefix or name.startswith(prefix + "/"))
