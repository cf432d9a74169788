"""Push and pull of complete stores between caches through a remote (pipeline.remote), on the toy pipeline: a
folder remote, an HTTP remote served on loopback by a real server, stores refused on arrival, a configured remote
consulted by plan and run, and an unreachable one."""
from __future__ import annotations

import contextlib
import json
import socket
import subprocess
import sys
import tarfile
import time
from pathlib import Path

import pytest

from pipeline.api import Workspace
from pipeline.errors import SetupError
from pipeline.remote import Remote
from tests.pipeline.helpers import complete_store_dirs, file_bytes, plan_actions, run_toy_cli, toy_log, toy_workspace

STAGES = ("gen", "double", "total")


def cache_bytes(root: Path) -> dict[str, dict[str, bytes]]:
    """stage/store name -> its files' bytes, for every complete store of a cache, read straight from disk."""
    return {f"{stage}/{p.name}": file_bytes(p) for stage in STAGES for p in complete_store_dirs(root, stage)}


@pytest.fixture
def source(tmp_path, monkeypatch):
    monkeypatch.setenv("TOY_LOG", str(tmp_path / "log"))
    ws = toy_workspace(tmp_path / "a")
    assert ws.run(scheduler="sync").ok
    return ws


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


@contextlib.contextmanager
def http_server(folder: Path):
    """``python -m http.server`` serving ``folder`` on loopback; yields its URL."""
    port = _free_port()
    proc = subprocess.Popen([sys.executable, "-m", "http.server", str(port), "--bind", "127.0.0.1",
                             "--directory", str(folder)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 20
        while True:
            with socket.socket() as sock:
                if sock.connect_ex(("127.0.0.1", port)) == 0:
                    break
            if time.monotonic() > deadline or proc.poll() is not None:
                raise RuntimeError("http.server did not start")
            time.sleep(0.05)
        yield f"http://127.0.0.1:{port}"
    finally:
        proc.kill()
        proc.wait()


def test_push_then_pull_into_another_cache_leaves_nothing_to_compute(source, tmp_path):
    remote = Remote(tmp_path / "remote")
    pushed = source.transfer("push", remote)
    assert [t.outcome for t in pushed] == ["pushed"] * 7
    assert [t.outcome for t in source.transfer("push", Remote(tmp_path / "remote"))] == ["present"] * 7
    other = toy_workspace(tmp_path / "b")
    pulled = other.transfer("pull", Remote(tmp_path / "remote"))
    assert [t.outcome for t in pulled] == ["pulled"] * 7
    assert cache_bytes(other.cache.root) == cache_bytes(source.cache.root)
    assert set(plan_actions(other.plan()).values()) == {"reuse"}
    before = len(toy_log(tmp_path / "log"))
    assert other.run(scheduler="sync").ok and len(toy_log(tmp_path / "log")) == before
    assert other.verify().corrupt == []


def test_push_writes_the_same_archive_bytes_from_any_cache(source, tmp_path):
    toy_workspace(tmp_path / "b").run(scheduler="sync")
    source.transfer("push", Remote(tmp_path / "r1"))
    toy_workspace(tmp_path / "b").transfer("push", Remote(tmp_path / "r2"))
    one = {p.relative_to(tmp_path / "r1"): p.read_bytes() for p in sorted((tmp_path / "r1").rglob("*")) if p.is_file()}
    two = {p.relative_to(tmp_path / "r2"): p.read_bytes() for p in sorted((tmp_path / "r2").rglob("*")) if p.is_file()}
    assert one == two and len(one) == 14  # an archive and an entry per store


def test_stage_filter_and_only_narrow_the_selection(source, tmp_path):
    remote = Remote(tmp_path / "remote")
    assert {t.item.unit.stage for t in source.transfer("push", remote, stages=["total"])} == {"total"}
    assert {t.item.unit.stage for t in source.transfer("push", remote, only=["gen"])} == {"gen"}
    with pytest.raises(SetupError, match="--stage nope: unknown stage"):
        source.transfer("push", remote, stages=["nope"])


def test_pull_over_http_from_a_real_server(source, tmp_path):
    source.transfer("push", Remote(tmp_path / "remote"))
    other = toy_workspace(tmp_path / "b")
    with http_server(tmp_path / "remote") as url:
        assert [t.outcome for t in other.transfer("pull", Remote(url))] == ["pulled"] * 7
        with pytest.raises(SetupError, match="remotes are read only"):
            other.transfer("push", Remote(url))
    assert cache_bytes(other.cache.root) == cache_bytes(source.cache.root)


def _archive(remote: Path, stage: str) -> Path:
    return sorted((remote / "stores" / stage).glob("*.tar"))[0]


def test_a_flipped_byte_in_a_remote_archive_is_refused_and_the_others_arrive(source, tmp_path):
    source.transfer("push", Remote(tmp_path / "remote"))
    archive = _archive(tmp_path / "remote", "gen")
    data = bytearray(archive.read_bytes())
    data[len(data) // 3] ^= 0x10
    archive.write_bytes(bytes(data))
    other = toy_workspace(tmp_path / "b")
    outcomes = {t.item.key: t for t in other.transfer("pull", Remote(tmp_path / "remote"))}
    bad = outcomes[archive.name[:-4]]
    assert bad.outcome == "refused" and "\n" not in bad.error
    assert bad.error.startswith(f"remote {tmp_path / 'remote'}: gen store {bad.item.key[:12]} refused")
    assert sorted(t.outcome for t in outcomes.values()) == ["pulled"] * 6 + ["refused"]
    assert not any(other.cache.store_path("gen", bad.item.key).parent.glob(f"{bad.item.key}*"))  # nothing left


def test_an_archive_whose_entry_was_rewritten_to_match_is_still_refused_by_the_array_checksums(source, tmp_path):
    """The entry's archive checksum guards the transfer; the record's array checksums guard the content."""
    import hashlib
    import io

    source.transfer("push", Remote(tmp_path / "remote"))
    archive = _archive(tmp_path / "remote", "gen")
    members = {}
    with tarfile.open(archive) as tar:
        for info in tar.getmembers():
            members[info.name] = (info, tar.extractfile(info).read() if info.isfile() else None)
    chunk = next(n for n, (_, body) in members.items() if n.startswith("values/c/") and body is not None)
    info, body = members[chunk]
    members[chunk] = (info, body[:-1] + bytes([body[-1] ^ 0xFF]))
    out = io.BytesIO()
    with tarfile.open(fileobj=out, mode="w", format=tarfile.USTAR_FORMAT) as tar:
        for info, body in members.values():
            tar.addfile(info, io.BytesIO(body) if body is not None else None)
    archive.write_bytes(out.getvalue())
    entry_path = archive.with_suffix(".json")
    entry = json.loads(entry_path.read_text())
    entry["archive"].update(sha256=hashlib.sha256(out.getvalue()).hexdigest(), bytes=len(out.getvalue()))
    entry_path.write_text(json.dumps(entry))
    other = toy_workspace(tmp_path / "b")
    bad = next(t for t in other.transfer("pull", Remote(tmp_path / "remote")) if t.item.key == archive.name[:-4])
    assert bad.outcome == "refused" and ("checksum" in bad.error or "unreadable" in bad.error)
    assert not other.cache.is_complete("gen", bad.item.key)


def test_a_configured_remote_is_pulled_from_not_computed(source, tmp_path, monkeypatch):
    source.transfer("push", Remote(tmp_path / "remote"), stages=["double", "total"])
    monkeypatch.setenv("NORMALS_REMOTE", str(tmp_path / "remote"))
    other = toy_workspace(tmp_path / "b")
    plan = other.plan()
    assert plan_actions(plan) == {"gen:t/a": "skip", "gen:t/b": "skip", "gen:t/c": "skip",
                                  "double:t/a": "skip", "double:t/b": "skip", "double:t/c": "skip",
                                  "total:t": "pull"}
    total = next(i for i in plan if i.unit.stage == "total")
    assert [r.kind for r in total.reasons] == ["remote", "missing"]
    before = len(toy_log(tmp_path / "log"))
    report = other.run(scheduler="threads")
    assert report.ok and len(toy_log(tmp_path / "log")) == before
    assert [r.status for r in report.results if r.unit.stage == "total"] == ["pulled"]
    # a unit that must compute pulls what it reads, and nothing upstream of that
    actions = plan_actions(other.plan(force=["total"]))
    assert actions["total:t"] == "run" and {actions[f"double:t/{m}"] for m in "abc"} == {"pull"}
    assert {actions[f"gen:t/{m}"] for m in "abc"} == {"skip"}
    report = other.run(scheduler="sync", force=["total"])
    assert report.ok and toy_log(tmp_path / "log")[before:] == ["total None"]
    # --no-remote: the same plan computes here
    local = Workspace(other.pipeline, other.manifest_paths, tmp_path / "c", remote=False)
    assert set(plan_actions(local.plan()).values()) == {"run"}


def test_the_remote_key_of_a_datasets_file_is_consulted(source, tmp_path, monkeypatch):
    monkeypatch.delenv("NORMALS_REMOTE", raising=False)
    source.transfer("push", Remote(tmp_path / "remote"))
    extra = tmp_path / "b" / "datasets.yaml"
    extra.parent.mkdir(parents=True)
    extra.write_text("remote: ../remote\n")  # relative to the file
    other = toy_workspace(tmp_path / "b")
    other.manifest_paths.append(extra)
    assert {i.action for i in other.plan()} == {"pull", "skip"}


def _cli(tmp_path: Path, *args: str, env: dict | None = None):
    return run_toy_cli([*args, "--manifest", str(tmp_path / "a" / "toy.yaml"), "--cache",
                        str(tmp_path / "b" / "cache")], env=env)


def test_an_unreachable_remote_is_one_line_and_exit_3_and_keep_going_computes_here(source, tmp_path):
    env = {"NORMALS_REMOTE": f"http://127.0.0.1:{_free_port()}", "TOY_LOG": str(tmp_path / "log")}
    proc = _cli(tmp_path, "plan", "--dataset", "t", env=env)
    err = proc.stderr.strip().splitlines()
    assert proc.returncode == 3 and len(err) == 1 and err[0].startswith("toy: error: remote http://127.0.0.1:")
    proc = _cli(tmp_path, "run", "--dataset", "t", "--scheduler", "sync", "--keep-going", env=env)
    assert proc.returncode == 0, proc.stderr
    assert "computing here instead (--keep-going)" in proc.stderr
    assert len(complete_store_dirs(tmp_path / "b" / "cache", "total")) == 1
    proc = _cli(tmp_path, "plan", "--dataset", "t", "--no-remote", env=env)
    assert proc.returncode == 0


def test_push_and_pull_commands(source, tmp_path):
    remote = str(tmp_path / "remote")
    proc = run_toy_cli(["push", remote, "--manifest", str(tmp_path / "a" / "toy.yaml"), "--dataset", "t", "--cache",
                        str(source.cache.root)])
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.splitlines()[-1].startswith("7 stores pushed (")
    proc = _cli(tmp_path, "pull", remote, "--dataset", "t", "--stage", "total")
    assert proc.returncode == 0 and proc.stdout.splitlines()[0].startswith("pulled total:t (total store ")
    assert "1 stores pulled" in proc.stdout.splitlines()[-1]
    archive = _archive(tmp_path / "remote", "gen")
    archive.write_bytes(archive.read_bytes()[:-700])
    proc = _cli(tmp_path, "pull", remote, "--dataset", "t")
    assert proc.returncode == 1
    refused = [line for line in proc.stderr.splitlines() if line]
    assert len(refused) == 1 and refused[0].startswith("refused gen:t/") and "refused:" in refused[0]


def test_two_pulls_at_once_fetch_each_store_once(source, tmp_path):
    import threading

    source.transfer("push", Remote(tmp_path / "remote"))
    outcomes: list[str] = []

    def pull() -> None:
        ws = toy_workspace(tmp_path / "b")
        outcomes.extend(t.outcome for t in ws.transfer("pull", Remote(tmp_path / "remote")))

    threads = [threading.Thread(target=pull) for _ in range(3)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    assert sorted(outcomes) == ["present"] * 14 + ["pulled"] * 7  # the unit lock: one fetch per store
    assert cache_bytes(toy_workspace(tmp_path / "b").cache.root) == cache_bytes(source.cache.root)
