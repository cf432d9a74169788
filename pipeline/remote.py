"""A remote of complete stores: a folder or an fsspec URL that caches push to and pull from.

```
<remote>/stores/<stage>/<key>.tar     the store directory's files, an uncompressed tar made alike on every machine
<remote>/stores/<stage>/<key>.json    {format, stage, key, archive: {name, sha256, bytes}, record}, written last
```

One request fetches one store, which suits object stores and HTTP. A store is on the remote once its ``.json``
entry is: push writes the archive first (to a ``.tmp-`` name then a rename on a folder remote; an object store's
upload appears whole or not at all) and the entry after it, so a reader never sees a partial store, and a store
whose entry is there is not pushed again. Pull streams the archive into a ``<key>.zarr.tmp-*`` sibling of the
store, checks its sha256 and size against the entry, the completion record inside against the entry's, and every
array against the record's checksums, then publishes with the same atomic move as a local write (under the unit's
lock, held by the caller). A store that fails a check is refused in one line naming it (a StoreError) and nothing
is published; a remote that cannot be reached or refuses access is a ``RemoteUnavailable`` (exit class 3).

Plain paths and ``file://`` are folder remotes; ``http://`` and ``https://`` are read only (fsspec's HTTP
filesystem, through aiohttp); any other protocol works where its fsspec package (s3fs, gcsfs, ...) is installed.
"""
from __future__ import annotations

import hashlib
import io
import json
import os
import shutil
import tarfile
import uuid
from pathlib import Path
from typing import Any

from pipeline.errors import ENVIRONMENT_ERRNOS, EnvironmentFault, SetupError, StoreError
from pipeline.store import missing_file, publish_tree, read_record, verify_arrays

FORMAT = 1
REMOTE_ENV = "NORMALS_REMOTE"
READ_ONLY = ("http", "https")
_BLOCK = 1 << 20


class RemoteUnavailable(EnvironmentFault):
    """The remote cannot be reached or refuses access: one line naming it."""


class _Hashing(io.RawIOBase):
    """A file object that passes reads (or writes) through to ``raw`` and hashes and counts the bytes."""

    def __init__(self, raw):
        self.raw, self.sha, self.bytes = raw, hashlib.sha256(), 0

    def readable(self) -> bool:
        return True

    def writable(self) -> bool:
        return True

    def readinto(self, buffer) -> int:
        data = self.raw.read(len(buffer))
        buffer[:len(data)] = data
        self.sha.update(data)
        self.bytes += len(data)
        return len(data)

    def write(self, data) -> int:
        self.raw.write(data)
        self.sha.update(data)
        self.bytes += len(data)
        return len(data)

    def drain(self) -> None:
        """Read (and hash) what the tar reader left unread: the archive's end padding."""
        while self.read(_BLOCK):
            pass


def _tar_store(store: Path, out) -> None:
    """Write the files of the store directory ``store`` to ``out`` as a tar whose bytes depend on the files' names
    and bytes alone (sorted, mtime 0, owner 0, fixed modes)."""
    with tarfile.open(fileobj=out, mode="w|", format=tarfile.USTAR_FORMAT) as tar:
        for path in sorted(store.rglob("*")):
            info = tarfile.TarInfo(path.relative_to(store).as_posix())
            info.mtime, info.uid, info.gid, info.uname, info.gname = 0, 0, 0, "", ""
            if path.is_dir():
                info.type, info.mode = tarfile.DIRTYPE, 0o755
                tar.addfile(info)
            else:
                info.mode, info.size = 0o644, path.stat().st_size
                with open(path, "rb") as fh:
                    tar.addfile(info, fh)


class Remote:
    """One remote, named by ``url`` (a folder path or an fsspec URL). Which stores it holds is listed once per
    stage folder (one request), a snapshot like the plan made from it."""

    def __init__(self, url: str | os.PathLike, base: Path | None = None):
        import fsspec

        text = os.fspath(url)
        if "://" not in text:
            path = Path(text).expanduser()
            text = str(path if path.is_absolute() else (base or Path.cwd()) / path)
        self.url = os.fspath(url)
        self.location = text  # what another process opens the same remote by
        try:
            self.fs, self.root = fsspec.core.url_to_fs(text)
        except (ImportError, ValueError) as exc:
            raise SetupError(f"remote {self.url}: {exc}") from None
        protocols = (self.fs.protocol,) if isinstance(self.fs.protocol, str) else tuple(self.fs.protocol)
        self.protocol = protocols[0]
        self.local = "file" in protocols or "local" in protocols
        self.read_only = any(p in READ_ONLY for p in protocols)
        self.root = self.root.rstrip("/")
        self._listed: dict[str, frozenset[str]] = {}

    def __str__(self) -> str:
        return self.url

    def _path(self, stage: str, name: str = "") -> str:
        return f"{self.root}/stores/{stage}" + (f"/{name}" if name else "")

    def _unavailable(self, exc: BaseException, doing: str) -> RemoteUnavailable:
        text = getattr(exc, "strerror", None) or str(exc) or type(exc).__name__
        return RemoteUnavailable(f"remote {self.url}: cannot {doing} ({' '.join(text.split())})")

    def has(self, stage: str, key: str) -> bool:
        """True if the remote holds a complete store of ``stage`` for ``key`` (its entry is there)."""
        if stage not in self._listed:
            try:
                names = self.fs.ls(self._path(stage), detail=False)
            except FileNotFoundError:
                names = []
            except Exception as exc:  # fsspec backends raise their own transport errors
                raise self._unavailable(exc, "list its stores") from None
            self._listed[stage] = frozenset(str(n).rstrip("/").rpartition("/")[2] for n in names)
        return f"{key}.json" in self._listed[stage]

    def entry(self, stage: str, key: str) -> dict[str, Any]:
        """The remote's entry of a store; StoreError if it is absent or malformed."""
        try:
            data = self.fs.cat_file(self._path(stage, f"{key}.json"))
        except FileNotFoundError:
            raise StoreError(f"remote {self.url}: no {stage} store {key[:12]}") from None
        except Exception as exc:
            raise self._unavailable(exc, f"read the entry of {stage} store {key[:12]}") from None
        try:
            entry = json.loads(data)
        except ValueError:
            entry = None
        if (not isinstance(entry, dict) or entry.get("format") != FORMAT or entry.get("key") != key
                or entry.get("stage") != stage or not isinstance(entry.get("record"), dict)
                or entry["record"].get("key") != key or not isinstance(entry.get("archive"), dict)):
            raise StoreError(f"remote {self.url}: {stage} store {key[:12]} refused: its entry is malformed")
        return entry

    def push(self, stage: str, store: Path, key: str) -> bool:
        """Copy the complete local store at ``store`` to the remote; False if the remote holds it already. The
        local store is verified first, so damage is not spread."""
        if self.read_only:
            raise SetupError(f"remote {self.url}: {self.protocol} remotes are read only; push to a folder or an "
                             f"object store")
        if self.has(stage, key):
            return False
        record = read_record(store, key)
        if record is None:
            raise StoreError(f"{store}: not a complete store for key {key[:12]}")
        verify_arrays(store, record)
        final = self._path(stage, f"{key}.tar")
        target = f"{final}.tmp-{os.getpid()}-{uuid.uuid4().hex[:12]}" if self.local else final
        try:
            self.fs.makedirs(self._path(stage), exist_ok=True)
            with self.fs.open(target, "wb") as raw:
                out = _Hashing(raw)
                _tar_store(store, out)
            if self.local:
                os.replace(target, final)
            entry = {"format": FORMAT, "stage": stage, "key": key, "record": record,
                     "archive": {"name": f"{key}.tar", "sha256": out.sha.hexdigest(), "bytes": out.bytes}}
            self._put_small(self._path(stage, f"{key}.json"), json.dumps(entry, sort_keys=True, indent=1).encode())
        except (StoreError, SetupError):
            raise
        except Exception as exc:
            raise self._unavailable(exc, f"write {stage} store {key[:12]}") from None
        finally:
            if self.local and os.path.lexists(target):
                os.unlink(target)
        self._listed.setdefault(stage, frozenset())
        self._listed[stage] |= {f"{key}.json"}
        return True

    def _put_small(self, path: str, data: bytes) -> None:
        """Write a small object whole: through a temporary and a rename on a folder remote."""
        if not self.local:
            self.fs.pipe_file(path, data)
            return
        tmp = f"{path}.tmp-{os.getpid()}-{uuid.uuid4().hex[:12]}"
        try:
            with open(tmp, "wb") as fh:
                fh.write(data)
                fh.flush()
                os.fsync(fh.fileno())
            os.replace(tmp, path)
        finally:
            if os.path.lexists(tmp):
                os.unlink(tmp)

    def pull(self, stage: str, final: Path, key: str) -> bool:
        """Fetch the remote's store of ``stage`` for ``key`` into the cache path ``final`` (``<key>.zarr``), checked
        before it is published; False if a complete store was there already. The caller holds the unit's lock."""
        existing = read_record(final, key)
        if existing is not None and missing_file(final, existing) is None:
            return False
        entry = self.entry(stage, key)
        archive = entry["archive"]
        tmp = final.with_name(f"{final.name}.tmp-{os.getpid()}-{uuid.uuid4().hex[:12]}")
        refused = f"remote {self.url}: {stage} store {key[:12]} refused"
        try:
            tmp.mkdir(parents=True)
            try:
                with self.fs.open(self._path(stage, f"{key}.tar"), "rb", block_size=_BLOCK) as raw:
                    src = _Hashing(raw)
                    with tarfile.open(fileobj=src, mode="r|") as tar:
                        tar.extractall(tmp, filter="data")
                    src.drain()
            except FileNotFoundError:
                raise StoreError(f"{refused}: its entry names an archive that is not there") from None
            except tarfile.TarError as exc:
                raise StoreError(f"{refused}: its archive is unreadable ({exc})") from None
            except OSError as exc:
                if exc.errno in ENVIRONMENT_ERRNOS and str(tmp) in str(exc.filename or ""):
                    raise  # the local disk refused: the cache's own environment error
                raise self._unavailable(exc, f"read {stage} store {key[:12]}") from None
            except Exception as exc:  # fsspec backends raise their own transport errors
                raise self._unavailable(exc, f"read {stage} store {key[:12]}") from None
            if src.sha.hexdigest() != archive.get("sha256") or src.bytes != archive.get("bytes"):
                raise StoreError(f"{refused}: its archive does not match its recorded checksum")
            if read_record(tmp, key) != entry["record"] or entry["record"].get("stage") != stage:
                raise StoreError(f"{refused}: its completion record differs from the remote's entry")
            try:
                verify_arrays(tmp, entry["record"])
            except StoreError as exc:
                raise StoreError(f"{refused}: {str(exc).replace(str(tmp), 'the pulled store')}") from None
            return publish_tree(tmp, final, key, replace=existing is not None)  # a damaged one is swapped out
        finally:
            if os.path.lexists(tmp):
                shutil.rmtree(tmp, ignore_errors=True)


def configured_remote(given: str | None, manifest_remote: tuple[str, Path] | None) -> Remote | None:
    """The remote plan and run consult: ``$NORMALS_REMOTE`` when set, else the datasets files' ``remote`` key
    (a relative folder is relative to the file that names it), else None. ``given``: the environment's value."""
    if given:
        return Remote(given)
    if manifest_remote is not None:
        url, base = manifest_remote
        return Remote(url, base)
    return None
