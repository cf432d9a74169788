"""Checks of a zarr array's chunk files: whether they carry checksums, and whether a checksummed array's files hold
what was written, without decoding most of them."""
from __future__ import annotations

import itertools
from pathlib import Path

import numpy as np


def same_bytes(a: np.ndarray, b: np.ndarray) -> bool:
    """True if two arrays of one dtype and shape hold the same bytes (NaNs compare by their bits)."""
    return np.array_equal(np.ascontiguousarray(a).reshape(-1).view(np.uint8),
                          np.ascontiguousarray(b).reshape(-1).view(np.uint8))


def has_chunk_checksums(array) -> bool:
    """True if every chunk of the zarr ``array`` carries a crc32c (its codecs end with zarr's Crc32cCodec)."""
    from zarr.codecs import Crc32cCodec

    return any(isinstance(codec, Crc32cCodec) for codec in array.compressors)


# one chunk in this many (and the last) is decoded again after a checksummed write
_DECODED_EVERY = 8


def checksummed_chunk_problem(folder: Path, array, expected: np.ndarray) -> str | None:
    """What is wrong with the chunk files of a checksummed zarr ``array`` at ``folder`` against ``expected``."""
    import google_crc32c

    grid = list(itertools.product(*(range(n) for n in array.cdata_shape)))
    fill = np.asarray(array.fill_value, dtype=expected.dtype)
    for index, coords in enumerate(grid):
        key = array.metadata.encode_chunk_key(coords)
        region = tuple(slice(i * c, min((i + 1) * c, s)) for i, c, s in zip(coords, array.chunks, array.shape))
        source = np.asarray(expected[region])
        try:
            data = np.fromfile(folder / key, dtype=np.uint8)
        except FileNotFoundError:
            if not same_bytes(source, np.broadcast_to(fill, source.shape)):
                return f"chunk {key} is missing"
            continue
        if data.size < 4 or google_crc32c.value(data[:-4]) != int.from_bytes(data[-4:].tobytes(), "little"):
            return f"chunk {key} does not match its crc32c"
        if (index % _DECODED_EVERY == 0 or index == len(grid) - 1) and not same_bytes(array[region], source):
            return f"chunk {key} decodes to other values"
    return None
