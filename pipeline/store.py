"""One zarr store: written to a temporary sibling, verified, sealed with a completion record, renamed into place.

Layout of a complete store ``<key>.zarr/``: a zarr v3 group whose arrays are the stage's declared outputs, and
``_complete.json`` = {key, stage, arrays: {name: {sha256, dtype, shape}}, attrs}. The completion record is written
last inside the temporary directory and the directory is then renamed, so a crash at any moment leaves either no
``<key>.zarr`` or a whole one. Readers open only a directory whose record names the key they ask for.
"""
from __future__ import annotations

import json
import os
import shutil
import uuid
from collections.abc import Mapping
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.errors import StoreError
from pipeline.keys import array_digest, canonical_json
from pipeline.stage import Output

RECORD = "_complete.json"
_DEFAULT_CHUNK_ROWS = 1 << 16
# blosc lz4 with byte shuffle: on the kNN index of a 100k cloud it wrote 4x faster than zstd-3, read faster and
# stored less (34.8 vs 37.2 MB of 56 MB raw); see benchmarks/store_layout.py.
COMPRESSOR = {"cname": "lz4", "clevel": 5, "shuffle": "shuffle"}


def write_json_atomic(path: Path, value: Any) -> None:
    """Write JSON to ``path`` through a temporary sibling and a rename, so readers see old or new, never half."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp-{uuid.uuid4().hex}")
    with open(tmp, "w", encoding="utf-8") as fh:
        json.dump(value, fh, sort_keys=True, indent=1, allow_nan=False)
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)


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
                    raise StoreError(f"stage {stage!r} output {out.name!r} must have shape {out.shape}; got {arr.shape}")
            elif dim in sizes and sizes[dim][0] != size:
                other_size, other = sizes[dim]
                raise StoreError(f"stage {stage!r}: dimension {dim} is {size} in {out.name!r} but {other_size} in {other!r}")
            else:
                sizes.setdefault(dim, (size, out.name))


def _chunks(out: Output, shape: tuple[int, ...]) -> tuple[int, ...]:
    if out.chunks is not None:
        return tuple(max(1, min(c or s, s)) for c, s in zip(out.chunks, shape))
    rows = out.chunk_rows or _DEFAULT_CHUNK_ROWS
    if not shape:
        return ()
    return (max(1, min(rows, shape[0])),) + tuple(max(1, s) for s in shape[1:])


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


def publish(final: Path, key: str, stage: str, outputs: tuple[Output, ...], arrays: Mapping[str, np.ndarray],
            attrs: Mapping[str, Any], replace: bool = False) -> bool:
    """Write a complete store at ``final`` (``<key>.zarr``) atomically.

    Returns True if this call published, False if a complete store for ``key`` was already there (a concurrent
    writer won; its bytes are the same by construction). With ``replace`` an existing store is swapped out.
    """
    check_arrays(outputs, arrays, stage)
    attrs_json = json.loads(canonical_json(dict(attrs)))
    final.parent.mkdir(parents=True, exist_ok=True)
    tmp = final.with_name(f"{final.name}.tmp-{os.getpid()}-{uuid.uuid4().hex[:12]}")
    try:
        digests = _write_verified(tmp, outputs, arrays, attrs_json)
        record = {"key": key, "stage": stage, "attrs": attrs_json,
                  "arrays": {name: {"sha256": digests[name], "dtype": np.dtype(arrays[name].dtype).str,
                                    "shape": list(arrays[name].shape)} for name in sorted(arrays)}}
        write_json_atomic(tmp / RECORD, record)
        if replace and final.exists():
            trash = final.with_name(f"{final.name}.old-{uuid.uuid4().hex[:12]}")
            os.rename(final, trash)
            shutil.rmtree(trash, ignore_errors=True)
        try:
            os.rename(tmp, final)
        except OSError:
            if read_record(final, key) is not None:
                return False
            raise
        _fsync_dir(final.parent)
        return True
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)


def _write_verified(tmp: Path, outputs: tuple[Output, ...], arrays: Mapping[str, np.ndarray],
                    attrs: dict) -> dict[str, str]:
    """Write the zarr group at ``tmp``, read it back against ``arrays``, fsync its files; return name -> sha256.

    The checksums are taken while zarr writes and the chunk files are fsynced while they are read back: hashlib,
    blosc and fsync release the GIL, so the steps overlap on a second core instead of adding up.
    """
    import zarr
    from zarr.codecs import BloscCodec

    with ThreadPoolExecutor(2) as pool:
        digests = {name: pool.submit(array_digest, np.ascontiguousarray(arrays[name])) for name in sorted(arrays)}
        group = zarr.open_group(store=str(tmp), mode="w-")
        group.attrs.update(attrs)
        for out in outputs:
            data = np.ascontiguousarray(arrays[out.name])
            zarr_array = group.create_array(out.name, shape=data.shape, dtype=data.dtype, chunks=_chunks(out, data.shape),
                                            compressors=[BloscCodec(**COMPRESSOR)], fill_value=out.fill)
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
    return record if record.get("key") == key else None


def _same_bytes(a: np.ndarray, b: np.ndarray) -> bool:
    """True if two arrays of one dtype and shape hold the same bytes (NaNs compare by their bits)."""
    return np.array_equal(np.ascontiguousarray(a).reshape(-1).view(np.uint8),
                          np.ascontiguousarray(b).reshape(-1).view(np.uint8))


def _check_read_back(path: Path, arrays: Mapping[str, np.ndarray]) -> None:
    """Re-read a just-written store and require the same dtype, shape and bytes as the arrays it was given (a byte
    comparison: cheaper than hashing the read-back, and equal bytes mean equal recorded checksums)."""
    import zarr

    group = zarr.open_group(store=str(path), mode="r")
    for name, expected in arrays.items():
        data = group[name][...]
        if data.dtype != expected.dtype or data.shape != expected.shape or not _same_bytes(data, expected):
            raise StoreError(f"{path}: array {name!r} reads back different from what was written")


def _verify_arrays(path: Path, record: dict) -> None:
    import zarr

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
    _verify_arrays(path, record)


class StoreReader:
    """Read-only view of one complete store. ``reader[name]`` loads an array whole and checks its checksum, so a
    damaged store is never silently used."""

    def __init__(self, path: Path, key: str):
        record = read_record(path, key)
        if record is None:
            raise StoreError(f"{path}: not a complete store for key {key[:12]}")
        self.path = path
        self.key = key
        self.record = record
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
            import zarr

            if name not in self.record["arrays"]:
                raise KeyError(f"store {self.path.name} has no array {name!r}; it has {sorted(self.record['arrays'])}")
            try:
                data = zarr.open_group(store=str(self.path), mode="r")[name][...]
            except Exception as exc:
                raise StoreError(f"{self.path}: array {name!r} unreadable ({type(exc).__name__}: {exc})") from exc
            if array_digest(data) != self.record["arrays"][name]["sha256"]:
                raise StoreError(f"{self.path}: array {name!r} does not match its recorded checksum")
            data.setflags(write=False)
            self._cache[name] = data
        return self._cache[name]

    def zarr_array(self, name: str):
        """The zarr array itself, read-only, for row-block reads of data that outgrows memory (not checksummed)."""
        import zarr

        return zarr.open_group(store=str(self.path), mode="r")[name]
