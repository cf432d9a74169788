"""Damage found without verify: a store records its files' sizes and checksums every chunk (crc32c), so a deleted
or truncated chunk is seen by the plan (one stat per file) and a flipped byte by the first read of its chunk; either
way the store is set aside and recomputed where a result needs it, never used."""
import json
import shutil

import numpy as np
import pytest

from pipeline.errors import StoreError
from pipeline.store import RECORD, StoreReader
from tests.pipeline.helpers import complete_store_dirs, file_bytes, plan_actions, toy_workspace


@pytest.fixture
def ws(tmp_path, monkeypatch):
    monkeypatch.setenv("TOY_LOG", str(tmp_path / "log"))
    ws = toy_workspace(tmp_path, shapes={"a": 200, "b": 20})
    assert ws.run(scheduler="sync").ok
    return ws


def _gen_store(ws, member="a"):
    key = next(i.key for i in ws.plan() if str(i.unit) == f"gen:t/{member}")
    return ws.cache.store_path("gen", key), key


def _chunks(store):
    return sorted(p for p in (store / "values" / "c").rglob("*") if p.is_file())


def test_the_record_lists_every_file_with_its_size(ws):
    store, _ = _gen_store(ws)
    files = json.loads((store / RECORD).read_text())["files"]
    on_disk = {p.relative_to(store).as_posix(): p.stat().st_size for p in store.rglob("*")
               if p.is_file() and p.name != RECORD}
    assert files == on_disk and len(_chunks(store)) == 4  # 200 rows in chunks of 64 rows


@pytest.mark.parametrize("how", ["delete", "truncate"])
def test_a_deleted_or_truncated_chunk_is_planned_as_damaged_and_recomputed(ws, how):
    store, key = _gen_store(ws)
    expected = file_bytes(store)
    chunk = _chunks(store)[1]
    if how == "delete":
        chunk.unlink()
    else:
        chunk.write_bytes(chunk.read_bytes()[:-3])
    name = chunk.relative_to(store).as_posix()
    item = next(i for i in ws.plan(only=["gen"]) if i.key == key)
    assert item.action == "run" and item.reasons[0].kind == "corrupt"
    assert item.reasons[0].detail.startswith(f"damaged store: {name} is ")
    assert not ws.cache.is_complete("gen", key)
    # under complete results it is not needed: skipped, and never reused
    unneeded = next(i for i in ws.plan() if i.key == key)
    assert unneeded.action == "skip" and unneeded.reasons[1] == item.reasons[0]
    assert ws.run(scheduler="sync", only=["gen"]).ok
    assert file_bytes(store) == expected
    assert [p for p in store.parent.iterdir() if p.name.startswith(f"{key}.zarr.corrupt-")]


def test_a_flipped_byte_fails_the_read_of_its_chunk(ws):
    store, key = _gen_store(ws)
    chunk = _chunks(store)[0]
    data = bytearray(chunk.read_bytes())
    data[len(data) // 2] ^= 0x04
    chunk.write_bytes(bytes(data))
    assert ws.cache.is_complete("gen", key)  # same size: only a read can tell
    with pytest.raises(Exception, match="checksum"):
        StoreReader(store, key).zarr_array("values")[:64]  # a row-block read, not the whole-array check
    with pytest.raises(StoreError, match="set aside as"):
        StoreReader(store, key)["values"]
    assert not store.exists()


def test_a_store_recorded_before_the_file_list_stays_complete_and_readable(ws):
    store, key = _gen_store(ws, "b")
    record = json.loads((store / RECORD).read_text())
    del record["files"]
    (store / RECORD).write_text(json.dumps(record))
    assert ws.cache.is_complete("gen", key) and plan_actions(ws.plan())["gen:t/b"] == "reuse"
    assert StoreReader(store, key)["ids"].tolist() == list(range(20))
    assert ws.verify().corrupt == []


def test_verify_names_the_missing_chunk(ws):
    store, key = _gen_store(ws)
    chunk = _chunks(store)[-1]
    chunk.unlink()
    (bad,) = ws.verify().corrupt
    assert f"{chunk.relative_to(store).as_posix()} is missing" in bad.error
    assert complete_store_dirs(ws.cache.root, "gen") and not store.exists()
    shutil.rmtree(bad.path)
    assert np.isfinite(1.0)
