"""The cache repairs itself: a store without its completion record is planned as incomplete and recomputed; a damaged
upstream found during a run is set aside and recomputed by the same run; temporaries of writers that are gone are
removed at the start of a run while a live writer's are kept; a forced replace swaps the store atomically; verify and
forced rewrites running together neither fail nor set a good store aside."""
import json
import os
import shutil
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from pipeline import store as store_mod
from pipeline.stage import Output
from pipeline.store import RECORD, publish, read_record
from tests.pipeline.helpers import complete_store_dirs, file_bytes, store_dirs, toy_workspace

OUTPUTS = (Output("points", ("N", 3), "float32"),)


def _damage(store):
    chunk = next(p for p in sorted((store / "values").rglob("*")) if p.is_file() and p.name != "zarr.json")
    chunk.write_bytes(chunk.read_bytes()[:-3] + b"xyz")


def _dead_pid() -> int:
    proc = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    return int(proc.stdout)


def test_a_deleted_completion_record_is_planned_as_incomplete_and_a_run_recomputes_it(tmp_path):
    ws = toy_workspace(tmp_path, shapes={"a": 10, "b": 20})
    assert ws.run(scheduler="sync").ok
    store = complete_store_dirs(ws.cache.root, "gen")[0]
    expected = file_bytes(store)
    (store / RECORD).unlink()
    item = next(i for i in ws.plan(only=["gen"]) if i.unit.stage == "gen" and i.key == store.name[:-5])
    assert item.action == "run" and item.reasons[0].detail == "incomplete store (no completion record)"
    # no complete result reads it, so only a run that targets it recomputes it (the lazy plan)
    unneeded = next(i for i in ws.plan() if i.key == item.key)
    assert unneeded.action == "skip" and unneeded.reasons[1] == item.reasons[0]
    report = ws.run(scheduler="sync", only=["gen"])
    assert report.ok, [r.error for r in report.failures]
    assert file_bytes(store) == expected
    assert [p.name for p in store_dirs(ws.cache.root, "gen")] == sorted(p.name for p in
                                                                       complete_store_dirs(ws.cache.root, "gen"))
    assert {i.action for i in ws.plan()} == {"reuse"}


def test_verify_sets_an_incomplete_store_aside(tmp_path):
    ws = toy_workspace(tmp_path, shapes={"a": 10})
    ws.run(scheduler="sync")
    store = complete_store_dirs(ws.cache.root, "gen")[0]
    (store / RECORD).unlink()
    report = ws.verify()
    checked, corrupt = report.checked, report.corrupt
    assert checked == 3 and len(corrupt) == 1 and "no completion record" in corrupt[0].error
    assert corrupt[0].path.name.startswith(store.name + ".corrupt-") and not store.exists()


def test_a_damaged_upstream_found_in_a_run_is_set_aside_and_recomputed_by_the_same_run(tmp_path):
    ws = toy_workspace(tmp_path, shapes={"a": 10, "b": 20})
    ws.run(scheduler="sync")
    store = next(p for p in complete_store_dirs(ws.cache.root, "gen"))
    expected = file_bytes(store)
    _damage(store)
    report = ws.run(scheduler="sync", force=["double"], keep_going=True)
    assert report.ok and report.failures == []
    (found,) = report.recovered
    assert found.unit.stage == "double" and found.set_aside and "\n" not in found.error
    assert "set aside as" in found.error and "normals verify" in found.error
    assert [p for p in store_dirs(ws.cache.root, "gen") if ".corrupt-" in p.name]
    assert file_bytes(store) == expected  # recomputed in the same run, byte for byte
    damaged = next(i.unit.member for i in ws.plan() if i.key == store.name[:-5])
    statuses = {(r.unit.stage, r.unit.member): r.status for r in report.results}
    assert statuses == {("gen", "a"): "reused", ("gen", "b"): "reused", ("gen", damaged): "computed",
                        ("double", "a"): "computed", ("double", "b"): "computed", ("total", None): "reused"}
    assert {i.action for i in ws.plan()} == {"reuse"}
    after = ws.verify()
    assert (after.checked, after.corrupt) == (5, [])


def _fake_temps(ws, key, pid):
    folder = ws.cache.root / "stores" / "gen"
    paths = {"tmp": folder / f"{key}.zarr.tmp-{pid}-0a1b2c", "old": folder / f"{key}.zarr.old-{pid}-3d4e5f"}
    for path in paths.values():
        path.mkdir(parents=True)
        (path / "values").mkdir()
    units = ws.cache.root / "units" / "t" / "gen"
    units.mkdir(parents=True, exist_ok=True)
    paths["json"] = units / f".a.json.tmp-{pid}-abcdef"
    paths["json"].write_text("")
    paths["digests"] = ws.cache.root / f".file-digests.json.tmp-{pid}-abcdef"
    paths["digests"].write_text("")
    return paths


def test_stale_temporaries_are_removed_at_run_start_but_a_live_writers_are_kept(tmp_path):
    ws = toy_workspace(tmp_path, shapes={"a": 10, "b": 20})
    ws.run(scheduler="sync")
    key_a, key_b = sorted(p.name[:-5] for p in complete_store_dirs(ws.cache.root, "gen"))
    stale = _fake_temps(ws, key_a, _dead_pid())
    live = _fake_temps(ws, key_b, os.getpid())
    old_json = live["json"].with_name(f".b.json.tmp-{os.getpid()}-123456")
    old_json.write_text("")
    an_hour_ago = time.time() - 7200
    os.utime(old_json, (an_hour_ago, an_hour_ago))
    lock = ws.cache.lock(key_b)
    lock.acquire()
    try:
        assert ws.run(scheduler="sync").ok
    finally:
        lock.release()
    assert not any(p.exists() for p in stale.values()) and not old_json.exists()
    assert live["tmp"].is_dir() and live["old"].is_dir()  # its unit lock was held: a writer is using them
    assert live["json"].exists() and live["digests"].exists()  # this process is alive
    removed = ws.gc()
    assert {live["tmp"], live["old"]} <= set(removed) and not live["tmp"].exists()


def test_a_kill_after_the_exchange_leaves_the_old_store_in_a_temporary_the_next_run_removes(tmp_path):
    ws = toy_workspace(tmp_path, shapes={"a": 10})
    ws.run(scheduler="sync")
    store = complete_store_dirs(ws.cache.root, "gen")[0]
    leftover = store.with_name(f"{store.name}.tmp-{_dead_pid()}-00aa11bb22cc")
    shutil.copytree(store, leftover)  # a writer killed between the exchange and removing the old store leaves this
    assert ws.run(scheduler="sync").ok
    assert [p.name for p in store_dirs(ws.cache.root, "gen")] == [store.name]


@pytest.mark.skipif(store_mod._renameat2 is None, reason="no renameat2 on this platform")
def test_renameat2_exchange_swaps_two_directories(tmp_path):
    (tmp_path / "a").mkdir()
    (tmp_path / "a" / "x").write_text("a")
    (tmp_path / "b").mkdir()
    assert store_mod.exchange(tmp_path / "a", tmp_path / "b")
    assert [p.name for p in (tmp_path / "b").iterdir()] == ["x"] and not any((tmp_path / "a").iterdir())


@pytest.mark.parametrize("atomic", [True, False])
def test_a_forced_replace_leaves_nothing_behind_and_with_an_exchange_a_reader_never_sees_the_store_absent(
        tmp_path, monkeypatch, atomic):
    if atomic and store_mod._renameat2 is None:
        pytest.skip("no renameat2 on this platform")
    if not atomic:
        monkeypatch.setattr(store_mod, "exchange", lambda a, b: False)
    final = tmp_path / "k.zarr"
    rng = np.random.default_rng(0)
    publish(final, "k", "toy", OUTPUTS, {"points": rng.random((50, 3), dtype=np.float32)}, {"v": 0})
    stop, polls, absent = threading.Event(), [0], [0]

    def poll():
        while not stop.is_set():
            polls[0] += 1
            absent[0] += read_record(final, "k") is None

    thread = threading.Thread(target=poll)
    thread.start()
    try:
        for v in range(1, 31):
            assert publish(final, "k", "toy", OUTPUTS, {"points": rng.random((50, 3), dtype=np.float32)},
                           {"v": v}, replace=True)
    finally:
        stop.set()
        thread.join()
    assert json.loads((final / RECORD).read_text())["attrs"] == {"v": 30}
    assert [p.name for p in tmp_path.iterdir()] == ["k.zarr"]  # no .old- or .tmp- sibling
    assert polls[0] > 100
    if atomic:  # two renames (the fallback) leave a gap; an exchange must not
        assert absent[0] == 0, f"the store read as absent in {absent[0]} of {polls[0]} polls"


def test_publish_swaps_out_an_incomplete_store_instead_of_failing(tmp_path):
    final = tmp_path / "k.zarr"
    arrays = {"points": np.ones((5, 3), np.float32)}
    publish(final, "k", "toy", OUTPUTS, arrays, {})
    (final / RECORD).unlink()
    assert publish(final, "k", "toy", OUTPUTS, arrays, {})
    assert read_record(final, "k") is not None and [p.name for p in tmp_path.iterdir()] == ["k.zarr"]


def test_verify_and_forced_rewrites_together_raise_nothing_and_set_no_good_store_aside(tmp_path):
    writer_ws = toy_workspace(tmp_path, shapes={"a": 40, "b": 40})
    params = {"gen": {"rows": 8}}
    assert writer_ws.run(scheduler="sync", params=params).ok
    checker_ws = toy_workspace(tmp_path, shapes={"a": 40, "b": 40})
    errors, reports, stop = [], [], threading.Event()

    def force_loop():
        try:
            while not stop.is_set():
                report = writer_ws.run(scheduler="sync", force=["gen", "double"], params=params)
                assert report.ok, [r.error for r in report.failures]
        except Exception as exc:  # reported below: any exception of either side fails the test
            errors.append(exc)

    writer = threading.Thread(target=force_loop)
    writer.start()
    try:
        for _ in range(30):
            reports.append(checker_ws.verify())
    except Exception as exc:  # reported below
        errors.append(exc)
    finally:
        stop.set()
        writer.join()
    assert errors == []
    assert all(r.corrupt == [] for r in reports), [c.error for r in reports for c in r.corrupt]
    assert sum(len(r.busy) for r in reports) > 0, "the writer never overlapped verify: the test proved nothing"
    assert not [p for stage in ("gen", "double") for p in store_dirs(tmp_path / "cache", stage)
                if ".corrupt-" in p.name]
    after = checker_ws.verify()
    assert (after.checked, after.corrupt) == (5, [])


def test_verify_skips_a_store_whose_unit_lock_is_held_as_busy(tmp_path):
    ws = toy_workspace(tmp_path, shapes={"a": 10})
    ws.run(scheduler="sync")
    store = complete_store_dirs(ws.cache.root, "gen")[0]
    lock = ws.cache.lock(store.name[:-5])
    lock.acquire()
    try:
        report = ws.verify()
    finally:
        lock.release()
    assert report.checked == 2 and report.busy == [store]
