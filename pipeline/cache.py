"""The cache folder: where stores, unit records, locks and file digests live.

```
<root>/stores/<stage>/<key>.zarr            complete stores (see pipeline.store)
<root>/stores/<stage>/<key>.zarr.tmp-*      writes in progress, or left by a killed writer (gc removes them)
<root>/stores/<stage>/<key>.zarr.corrupt-*  stores `verify` found damaged, kept aside for a look (gc removes them)
<root>/units/<dataset>/<stage>/<shape>.json the provenance last published for a unit (explains plan reasons)
<root>/locks/<key>.lock                     one lock per unit key
<root>/work/<stage>/<key>/                  a unit's resumable working files until its store is published
<root>/logs/<stage>/<key>/                  a unit's unreproducible by-products (timing logs), kept with the unit
<root>/file-digests.json                    sha256 of input files, reused while size, mtime and inode agree
```
"""
from __future__ import annotations

import hashlib
import json
import os
import uuid
from pathlib import Path
from typing import Any

from filelock import FileLock

from pipeline.store import read_record, write_json_atomic

GLOBAL_SHAPE = "_global"


class Cache:
    """Paths and small records of one cache folder."""

    def __init__(self, root: Path | str):
        self.root = Path(root).resolve()

    def store_path(self, stage: str, key: str) -> Path:
        return self.root / "stores" / stage / f"{key}.zarr"

    def workdir(self, stage: str, key: str) -> Path:
        return self.root / "work" / stage / key

    def logdir(self, stage: str, key: str) -> Path:
        return self.root / "logs" / stage / key

    def unit_record_path(self, dataset: str, stage: str, shape: str | None) -> Path:
        return self.root / "units" / dataset / stage / f"{shape or GLOBAL_SHAPE}.json"

    def lock(self, key: str) -> FileLock:
        path = self.root / "locks" / f"{key}.lock"
        path.parent.mkdir(parents=True, exist_ok=True)
        return FileLock(str(path))

    def is_complete(self, stage: str, key: str) -> bool:
        return read_record(self.store_path(stage, key), key) is not None

    def has_corrupt(self, stage: str, key: str) -> bool:
        """True if `verify` set a damaged store for this key aside (and nothing has replaced it yet)."""
        folder = self.root / "stores" / stage
        return folder.is_dir() and any(folder.glob(f"{key}.zarr.corrupt-*"))

    def quarantine(self, stage: str, key: str) -> Path:
        """Move a damaged store aside so that nothing reads it and the next run recomputes it."""
        path = self.store_path(stage, key)
        target = path.with_name(f"{path.name}.corrupt-{uuid.uuid4().hex[:8]}")
        os.rename(path, target)
        return target

    def read_unit_record(self, dataset: str, stage: str, shape: str | None) -> dict | None:
        try:
            with open(self.unit_record_path(dataset, stage, shape), encoding="utf-8") as fh:
                return json.load(fh)
        except (OSError, ValueError):
            return None

    def write_unit_record(self, dataset: str, stage: str, shape: str | None, record: dict[str, Any]) -> None:
        path = self.unit_record_path(dataset, stage, shape)
        if self.read_unit_record(dataset, stage, shape) != record:
            write_json_atomic(path, record)

    def iter_store_dirs(self):
        """(stage, directory) for everything under stores/, complete or not."""
        base = self.root / "stores"
        if not base.is_dir():
            return
        for stage_dir in sorted(base.iterdir()):
            if stage_dir.is_dir():
                for entry in sorted(stage_dir.iterdir()):
                    yield stage_dir.name, entry


class FileDigests:
    """sha256 of input files, remembered by (size, mtime_ns, inode) so an unchanged file is not re-read."""

    def __init__(self, cache: Cache):
        self.path = cache.root / "file-digests.json"
        self._entries: dict[str, list] = {}
        self._dirty = False
        try:
            with open(self.path, encoding="utf-8") as fh:
                self._entries = json.load(fh)
        except (OSError, ValueError):
            self._entries = {}

    def digest(self, path: Path) -> str:
        path = Path(path).resolve()
        st = path.stat()
        stamp = [st.st_size, st.st_mtime_ns, st.st_ino]
        entry = self._entries.get(str(path))
        if entry is not None and entry[:3] == stamp:
            return entry[3]
        h = hashlib.sha256()
        with open(path, "rb") as fh:
            for block in iter(lambda: fh.read(1 << 20), b""):
                h.update(block)
        self._entries[str(path)] = [*stamp, h.hexdigest()]
        self._dirty = True
        return h.hexdigest()

    def save(self) -> None:
        if not self._dirty:
            return
        self.path.parent.mkdir(parents=True, exist_ok=True)
        with FileLock(str(self.path) + ".lock"):
            try:
                with open(self.path, encoding="utf-8") as fh:
                    merged = json.load(fh)
            except (OSError, ValueError):
                merged = {}
            merged.update(self._entries)
            write_json_atomic(self.path, merged)
        self._dirty = False
