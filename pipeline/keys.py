"""Cache keys: sha256 of the canonical JSON of everything that decides a result.

Canonical JSON: sorted keys, fixed separators, UTF-8, NaN and infinity refused. Values are normalised by type before
encoding; an array enters only as its dtype, shape and byte checksum; a type the normaliser does not know raises
``TypeError`` rather than getting an unstable token (never ``hash()``, never ``repr``).
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import math
from collections.abc import Mapping
from enum import Enum
from pathlib import PurePath
from typing import Any

import numpy as np
from pydantic import BaseModel


def normalise(value: Any) -> Any:
    """Map ``value`` onto plain JSON types (dict with str keys, list, str, int, float, bool, None)."""
    if value is None or isinstance(value, (bool, str)):
        return value
    if isinstance(value, int):
        return value
    if isinstance(value, float):
        if not math.isfinite(value):
            raise ValueError(f"cannot key a non-finite float: {value!r}")
        return value
    if isinstance(value, np.ndarray):
        return {"__array__": array_digest(value), "dtype": value.dtype.str, "shape": list(value.shape)}
    if isinstance(value, np.generic):
        return normalise(value.item())
    if isinstance(value, BaseModel):
        return normalise(value.model_dump(mode="json"))
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return normalise({f.name: getattr(value, f.name) for f in dataclasses.fields(value)})
    if isinstance(value, Enum):
        return normalise(value.value)
    if isinstance(value, PurePath):
        return value.as_posix()
    if isinstance(value, Mapping):
        out = {}
        for k, v in value.items():
            if not isinstance(k, str):
                raise TypeError(f"cannot key a mapping with a non-str key {k!r} ({type(k).__name__})")
            out[k] = normalise(v)
        return out
    if isinstance(value, (list, tuple)):
        return [normalise(v) for v in value]
    if isinstance(value, (set, frozenset)):
        items = [normalise(v) for v in value]
        return sorted(items, key=canonical_json)
    raise TypeError(f"cannot key a value of type {type(value).__name__}: {value!r}")


def canonical_json(value: Any) -> str:
    """The one text a value keys as: sorted keys, no whitespace, NaN refused."""
    return json.dumps(normalise(value), sort_keys=True, separators=(",", ":"), ensure_ascii=False, allow_nan=False)


def key_of(value: Any) -> str:
    """sha256 hex digest of ``canonical_json(value)``."""
    return hashlib.sha256(canonical_json(value).encode("utf-8")).hexdigest()


def array_digest(array: np.ndarray) -> str:
    """sha256 hex of an array's C-order bytes, its dtype and its shape (so reshapes and casts differ)."""
    h = hashlib.sha256()
    h.update(f"{array.dtype.str}|{array.shape}|".encode())
    h.update(np.ascontiguousarray(array).data)
    return h.hexdigest()
