"""Store contract: publish writes exactly the declared arrays atomically; readers open only complete stores; the
helpers read files on disk, not through the store."""
import json

import numpy as np
import pytest

from pipeline.errors import StoreError
from pipeline.stage import Output
from pipeline.store import RECORD, StoreReader, publish, verify_store
from tests.pipeline.helpers import file_bytes, zarr_read

OUTPUTS = (Output("points", ("N", 3), "float32"), Output("idx", ("N", 4), "int32", fill=-1, chunk_rows=7))


def _arrays(n=20):
    rng = np.random.default_rng(0)
    return {"points": rng.random((n, 3), dtype=np.float32), "idx": rng.integers(0, n, (n, 4)).astype(np.int32)}


def test_publish_writes_declared_arrays_record_and_attrs(tmp_path):
    final = tmp_path / "k1.zarr"
    arrays = _arrays()
    assert publish(final, "k1", "toy", OUTPUTS, arrays, {"diag": 1.5})
    for name, data in arrays.items():
        assert np.array_equal(zarr_read(final, name), data)
    record = json.loads((final / RECORD).read_text())
    assert record["key"] == "k1" and sorted(record["arrays"]) == ["idx", "points"]
    assert record["arrays"]["idx"]["dtype"] == "<i4" and record["attrs"] == {"diag": 1.5}
    assert [p.name for p in tmp_path.iterdir()] == ["k1.zarr"]  # no temporary sibling left
    assert json.loads((final / "idx" / "zarr.json").read_text())["fill_value"] == -1


@pytest.mark.parametrize("mutate,message", [
    (lambda a: a.pop("idx"), r"missing \['idx'\]"),
    (lambda a: a.update(extra=np.zeros(3)), r"undeclared \['extra'\]"),
    (lambda a: a.update(points=a["points"].astype(np.float64)), "'points' must be float32; got float64"),
    (lambda a: a.update(points=a["points"][:, :2]), r"'points' must have shape \('N', 3\); got \(20, 2\)"),
    (lambda a: a.update(idx=a["idx"][:5]), "dimension N is 5 in 'idx' but 20 in 'points'"),
    (lambda a: a.update(points=[[0, 0, 0]]), "must be a numpy array; got list"),
])
def test_publish_refuses_undeclared_or_misshapen_arrays_and_leaves_nothing(tmp_path, mutate, message):
    arrays = _arrays()
    mutate(arrays)
    with pytest.raises(StoreError, match=message):
        publish(tmp_path / "k.zarr", "k", "toy", OUTPUTS, arrays, {})
    assert list(tmp_path.iterdir()) == []


def test_a_second_publish_of_the_same_key_loses_and_keeps_the_first(tmp_path):
    final = tmp_path / "k.zarr"
    assert publish(final, "k", "toy", OUTPUTS, _arrays(), {})
    before = file_bytes(final)
    assert not publish(final, "k", "toy", OUTPUTS, _arrays(), {})
    assert file_bytes(final) == before and [p.name for p in tmp_path.iterdir()] == ["k.zarr"]


def test_replace_swaps_the_store(tmp_path):
    final = tmp_path / "k.zarr"
    publish(final, "k", "toy", OUTPUTS, _arrays(), {"v": 1})
    assert publish(final, "k", "toy", OUTPUTS, _arrays(), {"v": 2}, replace=True)
    assert json.loads((final / RECORD).read_text())["attrs"] == {"v": 2}
    assert [p.name for p in tmp_path.iterdir()] == ["k.zarr"]


def test_reader_refuses_stores_without_a_matching_record(tmp_path):
    final = tmp_path / "k.zarr"
    publish(final, "k", "toy", OUTPUTS, _arrays(), {})
    with pytest.raises(StoreError, match="not a complete store for key other"):
        StoreReader(final, "other")
    (final / RECORD).unlink()
    with pytest.raises(StoreError, match="not a complete store"):
        StoreReader(final, "k")


def test_reader_checks_checksums_and_returns_read_only_arrays(tmp_path):
    final = tmp_path / "k.zarr"
    arrays = _arrays()
    publish(final, "k", "toy", OUTPUTS, arrays, {})
    reader = StoreReader(final, "k")
    assert np.array_equal(reader["idx"], arrays["idx"]) and not reader["idx"].flags.writeable
    chunk = sorted(p for p in (final / "points").rglob("*") if p.is_file() and p.name != "zarr.json")[0]
    chunk.write_bytes(chunk.read_bytes()[:-1] + bytes([chunk.read_bytes()[-1] ^ 1]))
    with pytest.raises(StoreError, match="points"):
        StoreReader(final, "k")["points"]
    with pytest.raises(StoreError):
        verify_store(final, "k")


def test_empty_arrays_round_trip(tmp_path):
    final = tmp_path / "k.zarr"
    arrays = {"points": np.zeros((0, 3), np.float32), "idx": np.zeros((0, 4), np.int32)}
    publish(final, "k", "toy", OUTPUTS, arrays, {})
    verify_store(final, "k")
    assert StoreReader(final, "k")["idx"].shape == (0, 4)
