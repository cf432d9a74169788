"""Tiny data for tests: a generated dataset on top of the shipped manifest (the stage tests' module fixtures)."""
from pathlib import Path
from typing import Any

from pipeline.api import Workspace
from stages.app import PIPELINE, SHIPPED_MANIFEST


def tiny_dataset(root: Path, fields: str) -> tuple[Workspace, Path]:
    """The workspace of dataset ``tiny`` (kind generated; ``fields``: the rest of its YAML entry, one field per
    line) with an empty cache under ``root``, and its manifest."""
    manifest = root / "tiny.yaml"
    indented = "".join(f"    {line}\n" for line in fields.strip().splitlines())
    manifest.write_text("datasets:\n  tiny:\n    kind: generated\n" + indented)
    return Workspace(PIPELINE, [SHIPPED_MANIFEST, manifest], root / "cache"), manifest


def tiny_workspace(root: Path, fields: str, params: dict[str, dict[str, Any]],
                   only: tuple[str, ...] = ()) -> tuple[Workspace, Path]:
    """``tiny_dataset`` after a sync run of ``only`` (every stage when empty) under ``params``."""
    ws, manifest = tiny_dataset(root, fields)
    assert ws.run(datasets=["tiny"], params=params, only=list(only), scheduler="sync").ok
    return ws, manifest
