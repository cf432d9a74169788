"""Helpers for engine tests: toy workspaces and reading stores straight from disk (not through the store API)."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np

from pipeline.api import Workspace
from tests.pipeline import toy

REPO = Path(__file__).resolve().parents[2]


def toy_workspace(tmp_path: Path, shapes: dict[str, int] | None = None, fail: list[str] | None = None,
                  gen_version: int = 1) -> Workspace:
    tmp_path.mkdir(parents=True, exist_ok=True)
    manifest = tmp_path / "toy.yaml"
    shapes = shapes or {"a": 10, "b": 20, "c": 30}
    manifest.write_text(json.dumps({"default": "t", "datasets": {"t": {"kind": "toy", "shapes": shapes,
                                                                         "fail": fail or []}}}))
    return Workspace(toy.make_pipeline(gen_version), [toy.MANIFEST, manifest], tmp_path / "cache")


def run_toy_cli(args: list[str], env: dict | None = None, **kwargs) -> subprocess.CompletedProcess:
    full_env = {**os.environ, "PYTHONPATH": str(REPO), **(env or {})}
    return subprocess.run([sys.executable, "-m", "tests.pipeline.toy", *args], cwd=REPO, env=full_env,
                          capture_output=True, text=True, **kwargs)


def store_dirs(cache_root: Path, stage: str) -> list[Path]:
    folder = cache_root / "stores" / stage
    return sorted(folder.iterdir()) if folder.is_dir() else []


def complete_store_dirs(cache_root: Path, stage: str) -> list[Path]:
    """Store folders that read as complete: named <key>.zarr with a completion record naming that key."""
    out = []
    for path in store_dirs(cache_root, stage):
        record = path / "_complete.json"
        if path.name.endswith(".zarr") and record.is_file():
            if json.loads(record.read_text())["key"] == path.name[:-5]:
                out.append(path)
    return out


def file_bytes(store: Path) -> dict[str, bytes]:
    """relative path -> bytes of every file of a store folder, read directly from disk."""
    return {str(p.relative_to(store)): p.read_bytes() for p in sorted(store.rglob("*")) if p.is_file()}


def toy_log(path: Path) -> list[str]:
    return path.read_text().splitlines() if path.exists() else []


def plan_actions(plan) -> dict[str, str]:
    return {str(i.unit): i.action for i in plan}


def zarr_read(store: Path, name: str) -> np.ndarray:
    import zarr

    return zarr.open_group(store=str(store), mode="r")[name][...]
