"""Damage found without verify: a store records its files' sizes and checksums every chunk (crc32c), so a deleted
or truncated chunk is seen by the plan (one stat per file) and a flipped byte by the first read of its chunk; either
way the store is set aside and recomputed where a result needs it, by the run that found it, never used."""
import json

import numpy as np
import pytest

from pipeline.errors import StoreError
from pipeline.store import RECORD, StoreReader
from tests.pipeline.helpers import complete_store_dirs, file_bytes, plan_actions, run_toy_cli, toy_workspace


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


def _flip(store):
    chunk = _chunks(store)[0]
    data = bytearray(chunk.read_bytes())
    data[len(data) // 2] ^= 0x04
    chunk.write_bytes(bytes(data))


def _log_counts(tmp_path):
    lines = (tmp_path / "log").read_text().splitlines() if (tmp_path / "log").exists() else []
    return {line: lines.count(line) for line in lines}


def test_a_chain_of_damaged_stores_is_recomputed_in_one_run(ws, tmp_path):
    """total reads double, double reads gen: damage in both of a's is found one pass after the other."""
    gen, _ = _gen_store(ws)
    double = ws.cache.store_path("double", next(i.key for i in ws.plan() if str(i.unit) == "double:t/a"))
    expected = {p: file_bytes(p) for p in (gen, double)}
    _flip(gen)
    _flip(double)
    (tmp_path / "log").unlink()
    report = ws.run(scheduler="sync", force=["total"])  # not --keep-going: the first failure stops a pass
    assert report.ok, [r.error for r in report.failures]
    assert [(r.unit.stage, r.unit.member) for r in report.recovered] == [("total", None), ("double", "a")]
    assert {p: file_bytes(p) for p in expected} == expected
    assert _log_counts(tmp_path) == {"total None": 2, "double a": 2, "gen a": 1}
    assert ws.verify().corrupt == []


def test_units_that_failed_for_another_reason_are_not_run_again(tmp_path, monkeypatch):
    monkeypatch.setenv("TOY_LOG", str(tmp_path / "log"))
    ws = toy_workspace(tmp_path, shapes={"a": 200, "b": 20}, fail=["b"])
    assert not ws.run(scheduler="sync", keep_going=True).ok
    _flip(_gen_store(ws)[0])
    (tmp_path / "log").unlink()
    report = ws.run(scheduler="sync", force=["double"], keep_going=True)
    statuses = {str(r.unit): r.status for r in report.results}
    assert statuses == {"gen:t/a": "computed", "gen:t/b": "failed", "double:t/a": "computed",
                        "double:t/b": "skipped", "total:t": "skipped"}
    assert "toy failure" in next(r.error for r in report.failures)
    assert _log_counts(tmp_path) == {"double a": 2, "gen b": 1, "gen a": 1}


def test_the_cli_run_recomputes_a_damaged_input_and_says_so(ws, tmp_path):
    store, key = _gen_store(ws)
    expected = file_bytes(store)
    _flip(store)
    proc = run_toy_cli(["run", "--cache", str(ws.cache.root), "--manifest", str(tmp_path / "toy.yaml"),
                        "--force", "double", "--no-progress", "--scheduler", "threads"])
    assert proc.returncode == 0, proc.stderr
    (line,) = [x for x in proc.stderr.splitlines() if x.startswith("recomputed after damage")]
    assert "(found by double:t/a)" in line and f"{key}.zarr" in line and "checksum" in line
    assert file_bytes(store) == expected


def test_a_chunk_deleted_after_the_plan_fails_the_read_instead_of_reading_fill_values(ws):
    store, key = _gen_store(ws)
    reader = StoreReader(store, key)  # opened as a unit would open it, after its plan
    _chunks(store)[2].unlink()
    with pytest.raises(StoreError, match=r"array 'values' damaged: values/c/2/0 is missing; set aside as"):
        reader["values"]


def test_a_store_written_before_the_chunk_checksums_is_checked_by_its_sha256(tmp_path):
    from unittest import mock

    from zarr.codecs import BloscCodec

    from pipeline import store as store_mod
    from pipeline.stage import Output

    path = tmp_path / "k.zarr"
    values = np.arange(600, dtype=np.float32).reshape(200, 3)
    with mock.patch.object(store_mod, "chunk_codecs", lambda: [BloscCodec(**store_mod.COMPRESSOR)]):
        store_mod.publish(path, "k", "gen", (Output("values", ("N", 3), "float32", chunk_rows=64),),
                          {"values": values}, {})
    np.testing.assert_array_equal(StoreReader(path, "k")["values"], values)
    chunk = sorted(p for p in (path / "values" / "c").rglob("*") if p.is_file())[0]
    data = bytearray(chunk.read_bytes())
    data[-1] ^= 0x01  # blosc's lz4 may still decode it: only the sha256 tells
    chunk.write_bytes(bytes(data))
    with pytest.raises(StoreError, match="does not match its recorded checksum"):
        StoreReader(path, "k")["values"]
