"""One zarr store: written to a temporary sibling, verified, sealed with a completion record, renamed into place.

Layout of a complete store ``<key>.zarr/``: a zarr v3 group whose arrays are the stage's declared outputs, and
``_complete.json`` = {key, stage, arrays: {name: {sha256, dtype, shape}}, attrs, files: {relative path: bytes}}.
Every chunk carries a crc32c after its compression, so a read of a damaged chunk fails instead of returning other
numbers, and ``files`` lets a plan find a deleted or truncated chunk with one stat per file, without reading
(``missing_file``). Stores written before either was added have neither and stay readable. The completion record
is written last inside the temporary directory and the directory is then renamed, so a crash at any moment leaves
either no ``<key>.zarr`` or a whole one. Readers open only a directory whose record names the key they ask for.

A ``<key>.zarr`` without a valid record (its record deleted or damaged by hand) is incomplete: publish swaps it out
like a forced replace. Replacing swaps the directories with one ``renameat2(RENAME_EXCHANGE)`` on Linux, so
``<key>.zarr`` is never absent and a kill leaves at most a ``.tmp-`` sibling holding the old store; elsewhere it
falls back to two renames through an ``.old-`` sibling. Every write of a store happens under its unit's lock, which
is how cleanup tells a live writer's temporaries from a killed one's.
"""
from __future__ import annotations

import ctypes
import errno
import json
import os
import shutil
import sys
import uuid
from collections.abc import Mapping
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np
from filelock import Timeout

from pipeline.chunk_check import checksummed_chunk_problem, has_chunk_checksums, same_bytes
from pipeline.errors import ENVIRONMENT_ERRNOS, EnvironmentFault, SetAside, StoreError, refused_because
from pipeline.keys import array_digest, canonical_json
from pipeline.layout import cache_root, store_path, unit_lock
from pipeline.stage import Output

RECORD = "_complete.json"
_DEFAULT_CHUNK_ROWS = 1 << 16
# blosc lz4 with byte shuffle: on the kNN index of a 100k cloud it wrote 4x faster than zstd-3, read faster and
# stored less (34.8 vs 37.2 MB of 56 MB raw); see benchmarks/store_layout.py.
COMPRESSOR = {"cname": "lz4", "clevel": 5, "shuffle": "shuffle"}


def write_json_atomic(path: Path, value: Any) -> None:
    """Write JSON to ``path`` through a temporary sibling and a rename, so readers see old or new, never half.

    The temporary's name carries the writer's pid (``.<name>.tmp-<pid>-<hex>``) so that cleanup can tell a killed
    writer's leftover from a live one's; a failed write (a full disk) removes its temporary instead of leaving it."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}-{uuid.uuid4().hex}")
    try:
        with open(tmp, "w", encoding="utf-8") as fh:
            json.dump(value, fh, sort_keys=True, indent=1, allow_nan=False)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise


def file_sizes(store: Path) -> dict[str, int]:
    """relative path -> size in bytes of every file of a store directory but its completion record."""
    return {p.relative_to(store).as_posix(): p.stat().st_size for p in sorted(store.rglob("*"))
            if p.is_file() and p.name != RECORD}


def missing_file(path: Path, record: Mapping[str, Any]) -> str | None:
    """The first file the completion record lists that is gone or of another size, as a phrase; None when all are
    as recorded (or the record, written before ``files`` was, lists none)."""
    for name, size in (record.get("files") or {}).items():
        try:
            found = (path / name).stat().st_size
        except OSError:
            return f"{name} is missing"
        if found != size:
            return f"{name} is {found} bytes, recorded {size}"
    return None


def check_arrays(outputs: tuple[Output, ...], arrays: Mapping[str, np.ndarray], stage: str) -> None:
    """Refuse arrays that are not exactly the declared ones: names, ndim, fixed sizes, shared letters, dtypes."""
    declared = {o.name for o in outputs}
    if set(arrays) != declared:
        missing, extra = sorted(declared - set(arrays)), sorted(set(arrays) - declared)
        raise StoreError(f"stage {stage!r} returned arrays {sorted(arrays)}; declared {sorted(declared)}"
                         f" (missing {missing}, undeclared {extra})")
    sizes: dict[str, tuple[int, str]] = {}
    for out in outputs:
        arr = arrays[out.name]
        if not isinstance(arr, np.ndarray):
            raise StoreError(f"stage {stage!r} output {out.name!r} must be a numpy array; got {type(arr).__name__}")
        if arr.dtype != np.dtype(out.dtype):
            raise StoreError(f"stage {stage!r} output {out.name!r} must be {out.dtype}; got {arr.dtype}")
        if arr.ndim != len(out.shape):
            raise StoreError(f"stage {stage!r} output {out.name!r} must have shape {out.shape}; got {arr.shape}")
        for dim, size in zip(out.shape, arr.shape):
            if isinstance(dim, int):
                if size != dim:
                    raise StoreError(f"stage {stage!r} output {out.name!r} must have shape {out.shape}; "
                                     f"got {arr.shape}")
            elif dim in sizes and sizes[dim][0] != size:
                other_size, other = sizes[dim]
                raise StoreError(f"stage {stage!r}: dimension {dim} is {size} in {out.name!r} but {other_size} "
                                 f"in {other!r}")
            else:
                sizes.setdefault(dim, (size, out.name))


def _chunks(out: Output, shape: tuple[int, ...]) -> tuple[int, ...]:
    if out.chunks is not None:
        return tuple(max(1, min(c or s, s)) for c, s in zip(out.chunks, shape))
    rows = out.chunk_rows or _DEFAULT_CHUNK_ROWS
    if not shape:
        return ()
    return (max(1, min(rows, shape[0])),) + tuple(max(1, s) for s in shape[1:])


def chunk_codecs() -> list:
    """The bytes-to-bytes codecs of every chunk: compression, then the crc32c that every read of the chunk checks."""
    from zarr.codecs import BloscCodec, Crc32cCodec

    return [BloscCodec(**COMPRESSOR), Crc32cCodec()]


def _fsync_tree(root: Path) -> None:
    for dirpath, _, filenames in os.walk(root):
        for name in filenames:
            fd = os.open(os.path.join(dirpath, name), os.O_RDONLY)
            try:
                os.fsync(fd)
            finally:
                os.close(fd)


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


_AT_FDCWD = -100
_RENAME_EXCHANGE = 2


def _load_renameat2():
    """libc's ``renameat2`` where the platform has it (Linux, glibc 2.28+), else None."""
    if not sys.platform.startswith("linux"):
        return None
    try:
        fn = ctypes.CDLL(None, use_errno=True).renameat2
    except (OSError, AttributeError):
        return None
    fn.argtypes = [ctypes.c_int, ctypes.c_char_p, ctypes.c_int, ctypes.c_char_p, ctypes.c_uint]
    fn.restype = ctypes.c_int
    return fn


_renameat2 = _load_renameat2()


def exchange(a: Path, b: Path) -> bool:
    """Swap two existing paths in one atomic step; False where the kernel, libc or filesystem cannot."""
    if _renameat2 is None:
        return False
    if _renameat2(_AT_FDCWD, os.fsencode(a), _AT_FDCWD, os.fsencode(b), _RENAME_EXCHANGE) == 0:
        return True
    err = ctypes.get_errno()
    if err in (errno.ENOSYS, errno.EINVAL, errno.EOPNOTSUPP):
        return False
    raise OSError(err, os.strerror(err), str(b))


def _store_refused(final: Path, exc: OSError) -> EnvironmentFault:
    return EnvironmentFault(f"{final.parent}: {refused_because(exc)} ({exc.strerror or exc}) while writing store "
                            f"{final.name}")


def publish(final: Path, key: str, stage: str, outputs: tuple[Output, ...], arrays: Mapping[str, np.ndarray],
            attrs: Mapping[str, Any], replace: bool = False) -> bool:
    """Write a complete store at ``final`` (``<key>.zarr``) atomically; the caller holds the unit's lock.

    Returns True if this call published, False if a complete store for ``key`` was already there (a concurrent
    writer won; its bytes are the same by construction). With ``replace`` a complete store is swapped out; an
    incomplete one (no valid completion record) always is. The machine refusing a write (disk full, read-only
    folder) raises EnvironmentFault naming the folder, and nothing of the attempt is left behind.
    """
    check_arrays(outputs, arrays, stage)
    attrs_json = json.loads(canonical_json(dict(attrs)))
    tmp = final.with_name(f"{final.name}.tmp-{os.getpid()}-{uuid.uuid4().hex[:12]}")
    try:
        final.parent.mkdir(parents=True, exist_ok=True)
        digests = _write_verified(tmp, outputs, arrays, attrs_json)
        record = {"key": key, "stage": stage, "attrs": attrs_json,
                  "arrays": {name: {"sha256": digests[name], "dtype": np.dtype(arrays[name].dtype).str,
                                    "shape": list(arrays[name].shape)} for name in sorted(arrays)},
                  "files": file_sizes(tmp)}
        write_json_atomic(tmp / RECORD, record)
        if not _move_into_place(tmp, final, key, replace):
            return False
        _fsync_dir(final.parent)
        return True
    except OSError as exc:
        if exc.errno in ENVIRONMENT_ERRNOS:
            raise _store_refused(final, exc) from exc
        raise
    finally:
        if os.path.lexists(tmp):
            shutil.rmtree(tmp, ignore_errors=True)


def _move_into_place(tmp: Path, final: Path, key: str, replace: bool) -> bool:
    """Rename the sealed ``tmp`` to ``final``; if something is there, keep it (complete, no ``replace``: return
    False) or swap it out and remove it."""
    try:
        os.rename(tmp, final)
        return True
    except OSError as exc:
        if exc.errno not in (errno.ENOTEMPTY, errno.EEXIST, errno.ENOTDIR, errno.EISDIR):
            raise
    if not replace and read_record(final, key) is not None:
        return False
    if exchange(tmp, final):
        # tmp now holds the old store; the caller's cleanup removes it (or, after a kill, the next run's)
        return True
    trash = final.with_name(f"{final.name}.old-{os.getpid()}-{uuid.uuid4().hex[:12]}")
    os.rename(final, trash)
    os.rename(tmp, final)
    shutil.rmtree(trash, ignore_errors=True)
    return True


def _write_verified(tmp: Path, outputs: tuple[Output, ...], arrays: Mapping[str, np.ndarray],
                    attrs: dict) -> dict[str, str]:
    """Write the zarr group at ``tmp``, read it back against ``arrays``, fsync its files; return name -> sha256.

    The checksums are taken while zarr writes and the chunk files are fsynced while they are read back: hashlib,
    blosc and fsync release the GIL, so the steps overlap on a second core instead of adding up.
    """
    import zarr

    with ThreadPoolExecutor(2) as pool:
        digests = {name: pool.submit(array_digest, np.ascontiguousarray(arrays[name])) for name in sorted(arrays)}
        group = zarr.open_group(store=str(tmp), mode="w-")
        group.attrs.update(attrs)
        for out in outputs:
            data = np.ascontiguousarray(arrays[out.name])
            zarr_array = group.create_array(out.name, shape=data.shape, dtype=data.dtype,
                                            chunks=_chunks(out, data.shape), compressors=chunk_codecs(),
                                            fill_value=out.fill)
            if data.size:
                zarr_array[...] = data
        synced = pool.submit(_fsync_tree, tmp)
        _check_read_back(tmp, arrays)
        synced.result()
        return {name: digest.result() for name, digest in digests.items()}


def read_record(path: Path, key: str) -> dict | None:
    """The completion record of the store at ``path`` if it is complete and names ``key``; else None."""
    try:
        with open(path / RECORD, encoding="utf-8") as fh:
            record = json.load(fh)
    except (OSError, ValueError):
        return None
    return record if isinstance(record, dict) and record.get("key") == key else None


def seal_of(path: Path, key: str) -> tuple[dict | None, int] | None:
    """(the completion record naming ``key``, or None if there is none; the directory's inode) of the directory at
    ``path``, or None if there is no directory. Both come through one directory handle, so they describe the same
    directory even while a writer swaps another one into ``path``."""
    try:
        fd = os.open(path, os.O_RDONLY | os.O_DIRECTORY)
    except (FileNotFoundError, NotADirectoryError):
        return None
    try:
        ino = os.fstat(fd).st_ino
        try:
            with open(RECORD, encoding="utf-8", opener=lambda name, flags: os.open(name, flags, dir_fd=fd)) as fh:
                record = json.load(fh)
        except (OSError, ValueError):
            record = None
        return (record if isinstance(record, dict) and record.get("key") == key else None), ino
    finally:
        os.close(fd)


def set_aside(path: Path, key: str, seal: tuple[dict | None, int]) -> Path | None:
    """Rename the damaged store at ``path`` to a ``.corrupt-`` sibling so nothing reads it and the next run
    recomputes it, but only if it is still the directory ``seal`` describes (same inode and record): a store swapped
    in since it was found damaged is another store. Returns the new path, or None if it is gone or another store.
    The caller holds the unit's lock, so no writer swaps it between this check and the rename."""
    if seal_of(path, key) != seal:
        return None
    target = path.with_name(f"{path.name}.corrupt-{uuid.uuid4().hex[:8]}")
    try:
        os.rename(path, target)
    except FileNotFoundError:
        return None
    return target


def _check_read_back(path: Path, arrays: Mapping[str, np.ndarray]) -> None:
    """Re-read a just-written store against the arrays it was given; StoreError naming the array if it differs.

    Where the chunks carry a crc32c, every chunk file is checked against its checksum without decoding it (what
    reached the file is what the codecs produced), a chunk zarr left unwritten must hold only the fill value in the
    source, and one chunk in eight and the last are decoded and compared byte for byte (the codecs round-trip):
    about an eighth of a whole decode. What that gives up against decoding everything: a chunk written whole but
    under another chunk's key is caught only where the sample decodes it (a fault of the writing library, not of the
    disk). A store without the checksums is decoded whole and compared byte for byte (equal bytes mean equal
    recorded sha256s).
    """
    import zarr

    group = zarr.open_group(store=str(path), mode="r")
    for name, expected in arrays.items():
        array = group[name]
        if array.dtype != expected.dtype or array.shape != expected.shape:
            problem = f"is {array.dtype} {array.shape}"
        elif not has_chunk_checksums(array):
            problem = None if same_bytes(array[...], expected) else "differs"
        else:
            problem = checksummed_chunk_problem(path / name, array, expected)
        if problem is not None:
            raise StoreError(f"{path}: array {name!r} reads back different from what was written ({problem})")


def verify_arrays(path: Path, record: dict) -> None:
    """Re-read every array ``record`` names against its dtype, shape and checksum; StoreError if any differs."""
    import zarr

    gone = missing_file(path, record)
    if gone is not None:
        raise StoreError(f"{path}: {gone}")
    try:
        group = zarr.open_group(store=str(path), mode="r")
        for name in sorted(record["arrays"]):
            expected = record["arrays"][name]
            data = group[name][...]
            if data.dtype.str != expected["dtype"] or list(data.shape) != expected["shape"]:
                raise StoreError(f"{path}: array {name!r} is {data.dtype.str} {list(data.shape)}; "
                                 f"recorded {expected['dtype']} {expected['shape']}")
            if array_digest(data) != expected["sha256"]:
                raise StoreError(f"{path}: array {name!r} does not match its recorded checksum")
    except StoreError:
        raise
    except Exception as exc:  # any decode failure of a damaged chunk or metadata file means corrupt
        raise StoreError(f"{path}: unreadable ({type(exc).__name__}: {exc})") from exc


def verify_store(path: Path, key: str) -> None:
    """Re-read every array of a complete store against its recorded checksums; raise StoreError if any differs."""
    record = read_record(path, key)
    if record is None:
        raise StoreError(f"{path}: no completion record for key {key[:12]}")
    verify_arrays(path, record)


class StoreReader:
    """Read-only view of one complete store. ``reader[name]`` loads an array whole and checks it, so a damaged store
    is never silently used: every chunk against its crc32c as zarr decodes it, the array's files against the sizes
    the record lists (zarr would read a missing chunk as its fill value), and the store against a swap during the
    read; a store written before the chunk checksums, against the array's recorded sha256 instead. A store found
    damaged is set aside as ``verify`` would, and the SetAside error raised tells the run to recompute it
    (Workspace.run does, in a further pass). ``verify`` and a pull still compare every array's sha256."""

    def __init__(self, path: Path, key: str):
        seal = seal_of(path, key)
        if seal is None or seal[0] is None:
            raise StoreError(f"{path}: not a complete store for key {key[:12]}")
        self.path = path
        self.key = key
        self.record = seal[0]
        self._seal = seal
        self._cache: dict[str, np.ndarray] = {}

    @property
    def attrs(self) -> dict[str, Any]:
        return self.record["attrs"]

    @property
    def arrays(self) -> dict[str, dict]:
        """name -> {sha256, dtype, shape} as recorded."""
        return self.record["arrays"]

    def __contains__(self, name: str) -> bool:
        return name in self.record["arrays"]

    def __getitem__(self, name: str) -> np.ndarray:
        if name not in self._cache:
            if name not in self.record["arrays"]:
                raise KeyError(f"store {self.path.name} has no array {name!r}; it has {sorted(self.record['arrays'])}")
            problem = self._load(name)
            if problem is not None:
                now = seal_of(self.path, self.key)
                if now is not None and now[0] is not None and now != self._seal:
                    # a forced rewrite swapped another complete store in while this one was read: read that one
                    self.record, self._seal = now[0], now
                    self._cache.clear()
                    problem = self._load(name)
                if problem is not None:
                    raise self._damaged(problem)
        return self._cache[name]

    def _load(self, name: str) -> str | None:
        """Read ``name`` into the reader's cache; the problem in one line if it is unreadable or mismatched."""
        import zarr

        recorded = self.record["arrays"][name]
        try:
            array = zarr.open_group(store=str(self.path), mode="r")[name]
            data = array[...]
        except Exception as exc:  # any decode failure of a damaged chunk or metadata file means damaged
            return f"{self.path}: array {name!r} unreadable ({type(exc).__name__}: {exc})"
        if not has_chunk_checksums(array):
            if array_digest(data) != recorded["sha256"]:
                return f"{self.path}: array {name!r} does not match its recorded checksum"
        else:
            # the chunks were checked as they were decoded; the whole-array sha256 would cost twice the read
            files = {f: size for f, size in (self.record.get("files") or {}).items() if f.startswith(f"{name}/")}
            gone = missing_file(self.path, {"files": files})
            if gone is not None:
                return f"{self.path}: array {name!r} damaged: {gone}"
            if seal_of(self.path, self.key) != self._seal:
                return f"{self.path}: array {name!r} read while another store replaced this one"
            if (data.dtype.str, list(data.shape)) != (recorded["dtype"], list(recorded["shape"])):
                return f"{self.path}: array {name!r} is {data.dtype.str} {data.shape}, recorded " \
                       f"{recorded['dtype']} {tuple(recorded['shape'])}"
        data.setflags(write=False)
        self._cache[name] = data
        return None

    def _damaged(self, problem: str) -> StoreError:
        """Set this store aside (under its unit's lock, only if it is still the store that was read) and say so."""
        root = cache_root(self.path)
        if root is None:
            return StoreError(problem)
        lock = unit_lock(root, self.key)
        try:
            lock.acquire(timeout=0)
        except Timeout:
            return StoreError(f"{problem}; another run is rewriting it: run again once that run has finished")
        except EnvironmentFault:
            return StoreError(f"{problem}; not set aside (the cache is not writable): `normals verify` on a "
                              f"writable cache sets it aside")
        try:
            target = set_aside(store_path(root, self.path.parent.name, self.key), self.key, self._seal)
        except OSError as exc:
            return StoreError(f"{problem}; not set aside ({exc.strerror or exc}): `normals verify` on a writable "
                              f"cache does")
        finally:
            lock.release()
        if target is None:  # another reader set it aside, or a rewrite replaced it: read anew, it is not this store
            return SetAside(f"{problem}; it has been replaced since")
        return SetAside(f"{problem}; set aside as {target.name} to be recomputed "
                        f"(`normals verify` checks the other stores)")

    def zarr_array(self, name: str):
        """The zarr array itself, read-only, for row-block reads of data that outgrows memory (not checksummed)."""
        import zarr

        return zarr.open_group(store=str(self.path), mode="r")[name]


def publish_tree(tmp: Path, final: Path, key: str, replace: bool = False) -> bool:
    """Move a sealed store directory ``tmp`` (a ``<key>.zarr.tmp-*`` sibling of ``final`` holding the arrays and
    the completion record) into place, as ``publish`` does its own: True if it published, False if a complete store
    for ``key`` was already there. The caller holds the unit's lock and has verified ``tmp`` (a pulled store)."""
    _fsync_tree(tmp)
    if not _move_into_place(tmp, final, key, replace):
        return False
    _fsync_dir(final.parent)
    return True
