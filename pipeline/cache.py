"""The cache folder: where stores, unit records, locks and file digests live.

```
<root>/stores/<stage>/<key>.zarr            complete stores (see pipeline.store)
<root>/stores/<stage>/<key>.zarr.tmp-*      writes in progress, or left by a killed writer
<root>/stores/<stage>/<key>.zarr.old-*      a replaced store being removed (where no atomic exchange exists)
<root>/stores/<stage>/<key>.zarr.corrupt-*  stores found damaged, kept aside for a look (gc removes them)
<root>/units/<dataset>/<stage>/<member>.json the provenance last published for a unit (explains plan reasons)
<root>/locks/<key>.lock                     one lock per unit key
<root>/work/<stage>/<key>/                  a unit's resumable working files until its store is published
<root>/logs/<stage>/<key>/                  a unit's unreproducible by-products (timing logs), kept with the unit
<root>/file-digests.json                    sha256 of input files, reused while size, mtime and inode agree
```

Temporaries (``*.zarr.tmp-*``, ``*.zarr.old-*`` and the ``.*.json.tmp-<pid>-*`` of atomic JSON writes) that no live
process holds are removed at the start of every run and by gc (``Cache.clean_stale``).

What must be written and what may be lost: stores are the results, so a refused store write fails its unit with an
environment-class error. Unit records and the file-digest memo are written best effort: a unit record only explains
plan reasons (and lets gc keep the stores of a dataset that no longer resolves), the memo only saves re-hashing
input files, so on a full disk or a read-only cache losing them changes no result, and plan, status, inspect and a
run with nothing to compute still work.
"""
from __future__ import annotations

import hashlib
import json
import os
import shutil
import time
from pathlib import Path
from typing import Any

from filelock import FileLock, Timeout

from pipeline.errors import ENVIRONMENT_ERRNOS, EnvironmentFault
from pipeline.layout import UnitLock, cache_root, store_path, unit_lock
from pipeline.store import missing_file, read_record, seal_of, set_aside, write_json_atomic

GLOBAL_MEMBER = "_global"
# A JSON temporary whose pid is alive here is kept unless it is this old: then its pid was reused, or it was written
# from another machine sharing the cache (an atomic JSON write takes milliseconds, and losing one is harmless).
STALE_JSON_SECONDS = 3600.0


def _harmless_loss(exc: OSError) -> bool:
    """True for the machine refusing a best-effort write (full disk, read-only or unwritable folder)."""
    return exc.errno in ENVIRONMENT_ERRNOS


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's live process
        return True
    return True


def _json_temp_stale(path: Path, now: float) -> bool:
    """A ``.<name>.tmp-<pid>-<hex>`` left by a writer that is gone: its pid is not alive, or it is very old."""
    try:
        age = now - path.lstat().st_mtime
    except FileNotFoundError:
        return False
    pid_text = path.name.rpartition(".tmp-")[2].partition("-")[0]
    if pid_text.isdigit() and not _pid_alive(int(pid_text)):
        return True
    return age > STALE_JSON_SECONDS


class Cache:
    """Paths and small records of one cache folder."""

    def __init__(self, root: Path | str):
        self.root = Path(root).resolve()

    def store_path(self, stage: str, key: str) -> Path:
        return store_path(self.root, stage, key)

    def workdir(self, stage: str, key: str) -> Path:
        return self.root / "work" / stage / key

    def logdir(self, stage: str, key: str) -> Path:
        return self.root / "logs" / stage / key

    def unit_record_path(self, dataset: str, stage: str, member: str | None) -> Path:
        return self.root / "units" / dataset / stage / f"{member or GLOBAL_MEMBER}.json"

    @classmethod
    def of_store(cls, path: Path) -> "Cache | None":
        """The cache holding the store at ``path`` (``<root>/stores/<stage>/<key>.zarr``); None for one elsewhere."""
        root = cache_root(path)
        return None if root is None else cls(root)

    def lock(self, key: str) -> UnitLock:
        """The lock of unit ``key``: a writer holds it while any temporary of that unit's store exists."""
        return unit_lock(self.root, key)

    def is_complete(self, stage: str, key: str) -> bool:
        """A store with a completion record for ``key`` whose files are all there at their recorded sizes."""
        path = self.store_path(stage, key)
        record = read_record(path, key)
        return record is not None and missing_file(path, record) is None

    def damage(self, stage: str, key: str) -> str | None:
        """What is wrong with a sealed store whose files are not as recorded (a chunk deleted or truncated), as a
        phrase; None for a sound, absent or unsealed one."""
        path = self.store_path(stage, key)
        record = read_record(path, key)
        return missing_file(path, record) if record is not None else None

    def is_incomplete(self, stage: str, key: str) -> bool:
        """True if something is at the store's path without a completion record for ``key`` (a record deleted or
        damaged by hand); publishing swaps it out."""
        path = self.store_path(stage, key)
        return os.path.lexists(path) and read_record(path, key) is None

    def has_corrupt(self, stage: str, key: str) -> bool:
        """True if `verify` set a damaged store for this key aside (and nothing has replaced it yet)."""
        folder = self.root / "stores" / stage
        return folder.is_dir() and any(folder.glob(f"{key}.zarr.corrupt-*"))

    def quarantine(self, stage: str, key: str, seal: tuple[dict | None, int] | None = None) -> Path | None:
        """Move a damaged store aside so that nothing reads it and the next run recomputes it; the caller holds the
        unit's lock. ``seal`` (from ``store.seal_of`` when it was found damaged) restricts this to that very
        directory. Returns where it went, or None if the store is gone or has been replaced since."""
        path = self.store_path(stage, key)
        seal = seal if seal is not None else seal_of(path, key)
        return set_aside(path, key, seal) if seal is not None else None

    def read_unit_record(self, dataset: str, stage: str, member: str | None) -> dict | None:
        try:
            with open(self.unit_record_path(dataset, stage, member), encoding="utf-8") as fh:
                return json.load(fh)
        except (OSError, ValueError):
            return None

    def write_unit_record(self, dataset: str, stage: str, member: str | None, record: dict[str, Any]) -> None:
        """Best effort (see the module docstring): a full disk or read-only cache skips it, leaving no temporary."""
        path = self.unit_record_path(dataset, stage, member)
        if self.read_unit_record(dataset, stage, member) != record:
            try:
                write_json_atomic(path, record)
            except OSError as exc:
                if not _harmless_loss(exc):
                    raise

    def iter_store_dirs(self):
        """(stage, directory) for everything under stores/, complete or not."""
        base = self.root / "stores"
        if not base.is_dir():
            return
        for stage_dir in sorted(base.iterdir()):
            if stage_dir.is_dir():
                for entry in sorted(stage_dir.iterdir()):
                    yield stage_dir.name, entry

    def clean_stale(self, dry_run: bool = False) -> list[Path]:
        """Remove the temporaries of writers that are gone and return them: store temporaries (``.tmp-``,
        ``.old-``) whose unit lock is free (a writer holds it while they exist; the lock is kept while removing, so
        no writer starts on that unit meanwhile), and JSON temporaries whose pid is not alive. Best effort: what the
        machine refuses to remove (a read-only cache) stays, and a lock that cannot be taken counts as held."""
        removed = []
        for _, path in list(self.iter_store_dirs()):
            key, _, suffix = path.name.partition(".zarr")
            if not suffix.startswith((".tmp-", ".old-")):
                continue
            lock = self.lock(key)
            try:
                lock.acquire(timeout=0)
            except (Timeout, EnvironmentFault):
                continue
            try:
                if os.path.lexists(path):
                    removed.append(path)
                    if not dry_run:
                        shutil.rmtree(path, ignore_errors=True)
            finally:
                lock.release()
        now = time.time()
        units = self.root / "units"
        temps = sorted(units.rglob(".*.json.tmp-*")) if units.is_dir() else []
        temps += sorted(self.root.glob(".file-digests.json.tmp-*"))
        for path in temps:
            if _json_temp_stale(path, now):
                removed.append(path)
                if not dry_run:
                    try:
                        path.unlink()
                    except FileNotFoundError:
                        pass
                    except OSError as exc:
                        if not _harmless_loss(exc):
                            raise
        return removed


class StoreListing:
    """What a cache's store folders hold, for planning: one directory listing per stage folder (taken when that
    stage is first asked about) instead of a lookup or glob per key, and each present store's completion record
    read (and its files stat'ed) at most once. It answers as ``Cache.is_complete`` / ``is_incomplete`` / ``damage``
    / ``has_corrupt`` did when it was taken: a snapshot, like the plan made from it (the runner checks a store again
    before computing its unit)."""

    def __init__(self, cache: Cache):
        self.cache = cache
        self._names: dict[str, tuple[frozenset[str], frozenset[str]]] = {}
        self._records: dict[tuple[str, str], tuple[bool, str | None]] = {}

    def _listing(self, stage: str) -> tuple[frozenset[str], frozenset[str]]:
        """(the names in the stage's folder, the keys with a store set aside as corrupt)."""
        if stage not in self._names:
            try:
                names = frozenset(os.listdir(self.cache.root / "stores" / stage))
            except (FileNotFoundError, NotADirectoryError):
                names = frozenset()
            corrupt = frozenset(n.partition(".zarr.corrupt-")[0] for n in names if ".zarr.corrupt-" in n)
            self._names[stage] = (names, corrupt)
        return self._names[stage]

    def _sealed(self, stage: str, key: str) -> tuple[bool, str | None]:
        """(whether the store has a completion record for ``key``, what is wrong with its files or None)."""
        if (stage, key) not in self._records:
            path = self.cache.store_path(stage, key)
            record = read_record(path, key)
            self._records[stage, key] = (record is not None, missing_file(path, record) if record else None)
        return self._records[stage, key]

    def is_complete(self, stage: str, key: str) -> bool:
        return f"{key}.zarr" in self._listing(stage)[0] and self._sealed(stage, key) == (True, None)

    def is_incomplete(self, stage: str, key: str) -> bool:
        return f"{key}.zarr" in self._listing(stage)[0] and not self._sealed(stage, key)[0]

    def damage(self, stage: str, key: str) -> str | None:
        """``Cache.damage`` as of the listing."""
        return self._sealed(stage, key)[1] if f"{key}.zarr" in self._listing(stage)[0] else None

    def has_corrupt(self, stage: str, key: str) -> bool:
        return key in self._listing(stage)[1]


class FileDigests:
    """sha256 of input files, remembered by (size, mtime_ns, inode) so an unchanged file is not re-read."""

    def __init__(self, cache: Cache):
        self.path = cache.root / "file-digests.json"
        self._entries: dict[str, list] = {}
        self._dirty = False
        try:
            with open(self.path, encoding="utf-8") as fh:
                loaded = json.load(fh)
        except (OSError, ValueError):
            loaded = {}
        if isinstance(loaded, dict):
            self._entries = loaded

    def digest(self, path: Path) -> str:
        path = Path(path).resolve()
        st = path.stat()
        stamp = [st.st_size, st.st_mtime_ns, st.st_ino]
        entry = self._entries.get(str(path))
        if isinstance(entry, list) and len(entry) == 4 and entry[:3] == stamp:
            return entry[3]
        h = hashlib.sha256()
        with open(path, "rb") as fh:
            for block in iter(lambda: fh.read(1 << 20), b""):
                h.update(block)
        self._entries[str(path)] = [*stamp, h.hexdigest()]
        self._dirty = True
        return h.hexdigest()

    def save(self) -> None:
        """Merge this plan's digests into the memo file. Best effort (see the module docstring): on a full disk or
        a read-only cache the memo stays as it was and the next plan hashes those files again."""
        if not self._dirty:
            return
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            with FileLock(str(self.path) + ".lock"):
                try:
                    with open(self.path, encoding="utf-8") as fh:
                        merged = json.load(fh)
                except (OSError, ValueError):
                    merged = {}
                if not isinstance(merged, dict):
                    merged = {}
                merged.update(self._entries)
                write_json_atomic(self.path, merged)
        except OSError as exc:
            if not _harmless_loss(exc):
                raise
        self._dirty = False
