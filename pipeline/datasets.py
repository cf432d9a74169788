"""What the engine knows of a dataset: a name, its members, named groups of members, and per-member metadata.

The domain builds a :class:`DatasetView` from its manifest entry; stages use it to decide which members they apply
to and where their inputs are.
"""
from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any


@dataclass(frozen=True)
class DatasetView:
    """A resolved dataset.

    members: every member name, in a stable order.
    groups: named subsets of ``members`` (e.g. ``train``, ``test/None``).
    meta: per-member JSON-able data the domain needs (file paths, generator settings).
    entry: the validated manifest entry the view was resolved from.
    """

    name: str
    members: tuple[str, ...]
    groups: Mapping[str, tuple[str, ...]] = field(default_factory=dict)
    meta: Mapping[str, Mapping[str, Any]] = field(default_factory=dict)
    entry: Any = None

    def in_group(self, member: str, prefix: str) -> bool:
        """True if ``member`` is in group ``prefix`` or in any group named ``prefix/...``."""
        return any(member in group for name, group in self.groups.items()
                   if name == prefix or name.startswith(prefix + "/"))
