"""The read-back of a just-written store: a checksummed store's chunk files are checked against their crc32c (and a
sample decoded), a store without checksums is decoded whole; either way a chunk file that does not hold what was
written fails the publication, which leaves nothing behind."""
from unittest import mock

import numpy as np
import pytest
from zarr.codecs import BloscCodec

from pipeline import store
from pipeline.errors import StoreError
from pipeline.stage import Output

# 40 chunks of 16 rows, so the sampled decode (one chunk in eight and the last) skips most of them
OUTPUTS = (Output("idx", ("Q", "K"), "int32", fill=-1, chunk_rows=16), Output("kth", ("Q",), "float32"))


def _arrays(rows: int = 640) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(0)
    return {"idx": rng.integers(0, 1000, (rows, 8), dtype=np.int32),
            "kth": rng.random(rows, dtype=np.float32)}


def _plain_codecs() -> list:
    return [BloscCodec(**store.COMPRESSOR)]


def _publish_damaged(tmp_path, damage, arrays=None, codecs=store.chunk_codecs):
    """Publish with ``damage(chunk folder of idx)`` applied between zarr's write and the read-back."""
    original = store._check_read_back

    def damaged_then_checked(path, arrays):
        damage(path / "idx" / "c")
        return original(path, arrays)

    final = tmp_path / "k.zarr"
    with mock.patch.object(store, "_check_read_back", damaged_then_checked), \
            mock.patch.object(store, "chunk_codecs", codecs):
        return final, store.publish(final, "k", "s", OUTPUTS, arrays or _arrays(), {})


def _flip(folder):
    chunk = folder / "5" / "0"
    data = bytearray(chunk.read_bytes())
    data[len(data) // 2] ^= 0x10
    chunk.write_bytes(bytes(data))


def _delete(folder):
    (folder / "5" / "0").unlink()


def _swap(folder):
    # a whole, correctly checksummed chunk in the wrong place: chunk 1's bytes where chunk 16 belongs
    (folder / "16" / "0").write_bytes((folder / "1" / "0").read_bytes())


@pytest.mark.parametrize("damage, problem", [(_flip, "chunk c/5/0 does not match its crc32c"),
                                             (_delete, "chunk c/5/0 is missing"),
                                             (_swap, "chunk c/16/0 decodes to other values")])
def test_a_chunk_file_not_holding_what_was_written_fails_the_checksummed_publication(tmp_path, damage, problem):
    with pytest.raises(StoreError, match=f"array 'idx' reads back different from what was written \\({problem}\\)"):
        _publish_damaged(tmp_path, damage)
    assert list(tmp_path.iterdir()) == []


def test_a_chunk_of_only_the_fill_value_is_left_unwritten_and_accepted(tmp_path):
    arrays = _arrays()
    arrays["idx"][32:48] = -1  # chunk 2 holds only the fill value, so zarr writes no file for it
    final, published = _publish_damaged(tmp_path, lambda folder: None, arrays)
    assert published and not (final / "idx" / "c" / "2" / "0").exists()
    reader = store.StoreReader(final, "k")
    assert np.array_equal(reader["idx"], arrays["idx"]) and np.array_equal(reader["kth"], arrays["kth"])


def test_a_missing_chunk_that_held_values_is_refused_even_where_it_is_not_sampled(tmp_path):
    with pytest.raises(StoreError, match=r"chunk c/9/0 is missing"):
        _publish_damaged(tmp_path, lambda folder: (folder / "9" / "0").unlink())


def test_a_store_without_checksums_is_decoded_whole_and_a_misplaced_chunk_refused(tmp_path):
    def swap_unsampled(folder):
        (folder / "9" / "0").write_bytes((folder / "1" / "0").read_bytes())

    with pytest.raises(StoreError, match=r"array 'idx' reads back different from what was written \(differs\)"):
        _publish_damaged(tmp_path, swap_unsampled, codecs=_plain_codecs)
    assert list(tmp_path.iterdir()) == []


def test_an_undamaged_store_publishes_and_reads_back(tmp_path):
    final, published = _publish_damaged(tmp_path, lambda folder: None)
    reader = store.StoreReader(final, "k")
    assert published and all(np.array_equal(reader[name], value) for name, value in _arrays().items())
