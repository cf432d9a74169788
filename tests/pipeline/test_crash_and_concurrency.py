"""A SIGKILL at any point of a store write leaves nothing that reads as complete, and the rerun's bytes equal an
uninterrupted run's; two runs started together both succeed and compute each unit once."""
import json
import os
import subprocess
import sys
import textwrap

import pytest

from tests.pipeline.helpers import REPO, complete_store_dirs, file_bytes, store_dirs, toy_log, toy_workspace

# Each kill point patches one step of pipeline.store.publish so the writer SIGKILLs itself right there:
# (module, attribute path, n-th matching call, substring the call's arguments must contain).
KILL_POINTS = {
    "between-arrays": ("zarr", "Group.create_array", 2, ""),  # first array written, second not yet
    "before-verify": ("pipeline.store", "_check_read_back", 1, ""),
    "before-fsync": ("pipeline.store", "_fsync_tree", 1, ""),
    "record-half-written": ("pipeline.store", "os.replace", 1, "_complete.json"),
    "before-rename": ("pipeline.store", "os.rename", 1, ".zarr.tmp-"),
}

SCRIPT = textwrap.dedent("""
    import importlib, os, signal, sys
    from pathlib import Path
    from tests.pipeline.helpers import toy_workspace
    module, path, nth, needle = sys.argv[2], sys.argv[3], int(sys.argv[4]), sys.argv[5]
    owner = importlib.import_module(module)
    *parents, attr = path.split(".")
    for name in parents:
        owner = getattr(owner, name)
    original = getattr(owner, attr)
    calls = [0]
    def killer(*args, **kwargs):
        if needle in repr(args):
            calls[0] += 1
            if calls[0] == nth:
                os.kill(os.getpid(), signal.SIGKILL)
        return original(*args, **kwargs)
    setattr(owner, attr, killer)
    ws = toy_workspace(Path(sys.argv[1]), shapes={"a": 40})
    ws.run(scheduler="sync", params={"gen": {"rows": 8}})
""")


@pytest.mark.parametrize("point", sorted(KILL_POINTS))
def test_sigkill_during_a_store_write_leaves_no_complete_store(tmp_path, point):
    module, path, nth, needle = KILL_POINTS[point]
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    proc = subprocess.run([sys.executable, "-c", SCRIPT, str(tmp_path), module, path, str(nth), needle], cwd=REPO,
                          env=env, capture_output=True, text=True, timeout=120)
    assert proc.returncode == -9, proc.stderr
    ws = toy_workspace(tmp_path, shapes={"a": 40})
    params = {"gen": {"rows": 8}}
    assert complete_store_dirs(ws.cache.root, "gen") == []
    assert store_dirs(ws.cache.root, "gen"), "the killed writer left its temporary folder (the next run removes it)"
    gen_item = next(i for i in ws.plan(params=params) if i.unit.stage == "gen")
    assert gen_item.action == "run"
    assert ws.run(scheduler="sync", params=params).ok
    ref = toy_workspace(tmp_path / "ref", shapes={"a": 40})
    assert ref.run(scheduler="sync", params=params).ok
    for stage in ("gen", "double", "total"):
        ours = {p.name: file_bytes(p) for p in complete_store_dirs(ws.cache.root, stage)}
        theirs = {p.name: file_bytes(p) for p in complete_store_dirs(ref.cache.root, stage)}
        assert ours == theirs and len(ours) == 1
    assert [p.name for p in store_dirs(ws.cache.root, "gen")] == [gen_item.key + ".zarr"]  # the run's cleanup
    assert ws.gc(params=params) == []


def test_two_runs_started_together_both_succeed_and_compute_each_unit_once(tmp_path):
    toy_workspace(tmp_path, shapes={"a": 10, "b": 10, "c": 10, "d": 10})
    log = tmp_path / "log"
    env = {**os.environ, "PYTHONPATH": str(REPO), "TOY_LOG": str(log)}
    args = [sys.executable, "-m", "tests.pipeline.toy", "run", "--units", "--manifest", str(tmp_path / "toy.yaml"),
            "--cache", str(tmp_path / "cache"), "-p", "gen.sleep=0.3", "--scheduler", "threads", "--no-progress"]
    procs = [subprocess.Popen(args, cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for _ in range(2)]
    outs = [p.communicate(timeout=120) for p in procs]
    assert [p.returncode for p in procs] == [0, 0], outs
    lines = toy_log(log)
    assert sorted(lines) == sorted(set(lines)) and len(lines) == 9  # 4 gen + 4 double + 1 total, each once
    computed = sum(line.startswith("computed ") for out, _ in outs for line in out.splitlines())
    assert computed == 9


def test_byte_flipped_chunk_is_reported_by_verify_and_recomputed(tmp_path):
    ws = toy_workspace(tmp_path)
    ws.run(scheduler="sync")
    store = next(p for p in complete_store_dirs(ws.cache.root, "gen"))
    chunk = next(p for p in sorted((store / "values").rglob("*")) if p.is_file() and p.name != "zarr.json")
    data = bytearray(chunk.read_bytes())
    data[len(data) // 2] ^= 0xFF
    chunk.write_bytes(bytes(data))
    expected = {p.name: file_bytes(p) for p in complete_store_dirs(toy_workspace(tmp_path / "ref").cache.root, "gen")}
    report = ws.verify()
    checked, corrupt = report.checked, report.corrupt
    assert checked == 7 and len(corrupt) == 1 and corrupt[0].stage == "gen"
    assert store.name[:-5] in corrupt[0].path.name
    plan = {str(i.unit): i for i in ws.plan(only=["gen"])}
    flipped = [u for u, i in plan.items() if i.action == "run"]
    assert len(flipped) == 1 and plan[flipped[0]].reasons[0].kind == "corrupt"
    assert ws.run(scheduler="sync", only=["gen"]).ok
    after = ws.verify()
    assert (after.checked, after.corrupt) == (7, [])
    toy_workspace(tmp_path / "ref").run(scheduler="sync")
    ref = {p.name: file_bytes(p) for p in complete_store_dirs((tmp_path / "ref" / "cache"), "gen")}
    assert {p.name: file_bytes(p) for p in complete_store_dirs(ws.cache.root, "gen")} == ref
    assert expected == {}  # the reference cache was empty before its run


def test_a_damaged_upstream_is_found_by_its_reader_instead_of_being_used(tmp_path):
    ws = toy_workspace(tmp_path, shapes={"a": 10})
    ws.run(scheduler="sync")
    doubled = {p.name: file_bytes(p) for p in complete_store_dirs(ws.cache.root, "double")}
    store = complete_store_dirs(ws.cache.root, "gen")[0]
    chunk = next(p for p in sorted((store / "values").rglob("*")) if p.is_file() and p.name != "zarr.json")
    chunk.write_bytes(chunk.read_bytes()[:-3] + b"xyz")
    report = ws.run(scheduler="sync", force=["double"], keep_going=True)
    (found,) = report.recovered
    assert str(found.unit) == "double:t/a" and ("checksum" in found.error or "unreadable" in found.error)
    assert report.ok and {p.name: file_bytes(p) for p in complete_store_dirs(ws.cache.root, "double")} == doubled


def test_distributed_local_cluster_gives_the_same_keys_and_bytes_as_sync(tmp_path):
    distributed = pytest.importorskip("distributed")
    ref = toy_workspace(tmp_path / "sync")
    ref.run(scheduler="sync")
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
                                  dashboard_address=None) as cluster:
        ws = toy_workspace(tmp_path / "dist")
        report = ws.run(scheduler=cluster.scheduler_address)
    assert report.ok and {r.status for r in report.results} == {"computed"}
    assert [i.key for i in ws.plan()] == [i.key for i in ref.plan()]
    for stage in ("gen", "double", "total"):
        a = {p.name: file_bytes(p) for p in complete_store_dirs(ref.cache.root, stage)}
        b = {p.name: file_bytes(p) for p in complete_store_dirs(ws.cache.root, stage)}
        assert a == b and a
    records = sorted((ws.cache.root / "units").rglob("*.json"))
    assert len(records) == 7 and all(json.loads(r.read_text())["key"] for r in records)
