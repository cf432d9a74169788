"""A read-only cache and a full disk: locks and store writes fail as one environment-class line naming the folder;
plan, status, store reads, verify and a run with nothing to compute still work; best-effort writes (unit records,
the file-digest memo) are skipped without leaving a zero-byte temporary.

Tests run as root here, where chmod does not stop writes, so the machine's refusal is simulated by patching the os
calls that write under the cache folder."""
import builtins
import errno
import os

import pytest

from pipeline.cache import FileDigests
from pipeline.errors import EnvironmentFault, StoreError, classify
from tests.pipeline.helpers import complete_store_dirs, store_dirs, toy_workspace

WRITE_FLAGS = os.O_WRONLY | os.O_RDWR | os.O_CREAT | os.O_TRUNC | os.O_APPEND


def refuse_writes(monkeypatch, root, code=errno.EROFS):
    """Make every write under ``root`` fail with ``code``, as a read-only (EROFS) or unwritable (EACCES) mount."""
    root = str(root)

    def inside(path) -> bool:
        return isinstance(path, (str, os.PathLike)) and os.path.abspath(os.fspath(path)).startswith(root)

    def refuse(path):
        raise OSError(code, os.strerror(code), os.fspath(path))

    def guard(original, takes_write_flags=False):
        def patched(path, *args, **kwargs):
            if takes_write_flags and not (args and args[0] & WRITE_FLAGS):
                return original(path, *args, **kwargs)
            if inside(path) or kwargs.get("dir_fd") is not None:  # dir_fd: relative to a folder (rmtree)
                refuse(path)
            return original(path, *args, **kwargs)
        return patched

    real_open, real_mkdir = builtins.open, os.mkdir

    def open_(file, mode="r", *args, **kwargs):
        if inside(file) and any(c in mode for c in "wax+"):
            refuse(file)
        return real_open(file, mode, *args, **kwargs)

    def mkdir(path, *args, **kwargs):
        if inside(path):
            if os.path.isdir(path):
                raise FileExistsError(errno.EEXIST, "File exists", os.fspath(path))
            refuse(path)
        return real_mkdir(path, *args, **kwargs)

    monkeypatch.setattr(os, "open", guard(os.open, takes_write_flags=True))
    monkeypatch.setattr(builtins, "open", open_)
    monkeypatch.setattr(os, "mkdir", mkdir)
    for name in ("rename", "replace", "unlink", "remove", "rmdir"):
        monkeypatch.setattr(os, name, guard(getattr(os, name)))


def _damage(store):
    chunk = next(p for p in sorted((store / "values").rglob("*")) if p.is_file() and p.name != "zarr.json")
    chunk.write_bytes(chunk.read_bytes()[:-3] + b"xyz")


def test_a_lock_on_an_unwritable_cache_is_one_environment_line_naming_the_folder(tmp_path, monkeypatch):
    ws = toy_workspace(tmp_path, shapes={"a": 10})
    ws.run(scheduler="sync")
    refuse_writes(monkeypatch, ws.cache.root, errno.EACCES)
    with pytest.raises(EnvironmentFault) as info:
        ws.cache.lock("k" * 64).acquire()
    text = str(info.value)
    assert text.startswith(f"{ws.cache.root}/locks: read-only cache (Permission denied); ") and "\n" not in text
    assert classify(info.value) == "environment"
    with pytest.raises(EnvironmentFault, match=r"/locks: read-only cache \(Permission denied\)"):
        ws.run(scheduler="sync", force=["gen"])


def test_on_a_read_only_cache_plan_status_reads_verify_and_a_run_with_nothing_to_do_work(tmp_path, monkeypatch):
    ws = toy_workspace(tmp_path, shapes={"a": 10, "b": 20})
    assert ws.run(scheduler="sync").ok
    damaged = complete_store_dirs(ws.cache.root, "gen")[0]
    _damage(damaged)
    for record in sorted((ws.cache.root / "units").rglob("*.json")):
        record.unlink()  # a run would rewrite them: on a read-only cache it must skip that, not fail
    before = sorted(str(p) for p in ws.cache.root.rglob("*"))
    refuse_writes(monkeypatch, ws.cache.root)
    assert {i.action for i in ws.plan()} == {"reuse"}
    assert ws.status()["gen"]["complete"] == 2
    report = ws.run(scheduler="sync")
    assert report.ok and {r.status for r in report.results} == {"reused"}
    good = next(p for p in complete_store_dirs(ws.cache.root, "gen") if p != damaged)
    shape = "a" if ws.open("gen", "t", "a").path == good else "b"
    assert ws.open("gen", "t", shape)["values"].shape[1] == 3
    # the chunk's crc32c (or, for a store written without it, the array's sha256) refuses the flipped byte
    with pytest.raises(StoreError, match=r"(checksum do not match\..*\)|recorded checksum); not set aside \(the "
                                         r"cache is not writable\)"):
        ws.open("gen", "t", "b" if shape == "a" else "a")["values"]
    report = ws.verify()
    checked, corrupt = report.checked, report.corrupt
    assert checked == 5 and len(corrupt) == 1
    assert not corrupt[0].set_aside and corrupt[0].path == damaged
    assert "not set aside: read-only cache (Read-only file system)" in corrupt[0].error
    monkeypatch.undo()
    assert sorted(str(p) for p in ws.cache.root.rglob("*")) == before  # nothing written, nothing left


def test_the_file_digest_memo_is_skipped_on_a_read_only_cache(tmp_path, monkeypatch):
    ws = toy_workspace(tmp_path)
    data = tmp_path / "input.txt"
    data.write_text("points")
    (ws.cache.root).mkdir(parents=True)
    digests = FileDigests(ws.cache)
    first = digests.digest(data)
    refuse_writes(monkeypatch, ws.cache.root)
    digests.save()
    monkeypatch.undo()
    assert list(ws.cache.root.iterdir()) == []
    again = FileDigests(ws.cache)
    assert again.digest(data) == first
    again.save()
    assert (ws.cache.root / "file-digests.json").is_file()


def _fail_fsync_with_enospc(monkeypatch):
    def fsync(fd):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
    monkeypatch.setattr(os, "fsync", fsync)


def test_a_full_disk_with_nothing_to_compute_succeeds_and_leaves_no_zero_byte_temporary(tmp_path, monkeypatch):
    ws = toy_workspace(tmp_path, shapes={"a": 10})
    assert ws.run(scheduler="sync").ok
    for record in sorted((ws.cache.root / "units").rglob("*.json")):
        record.unlink()
    _fail_fsync_with_enospc(monkeypatch)
    report = ws.run(scheduler="sync")
    assert report.ok
    monkeypatch.undo()
    assert not [p for p in ws.cache.root.rglob("*") if ".tmp-" in p.name]
    assert not list((ws.cache.root / "units").rglob("*.json"))  # skipped: a unit record is best effort
    assert {i.action for i in ws.plan()} == {"reuse"}


def test_a_full_disk_fails_a_store_write_as_an_environment_error_and_leaves_nothing(tmp_path, monkeypatch):
    ws = toy_workspace(tmp_path, shapes={"a": 10})
    _fail_fsync_with_enospc(monkeypatch)
    report = ws.run(scheduler="sync", keep_going=True)
    monkeypatch.undo()
    (failed,) = report.failures
    assert failed.kind == "environment" and "\n" not in failed.error
    assert failed.error.startswith(f"{ws.cache.root}/stores/gen: disk full (No space left on device)")
    assert store_dirs(ws.cache.root, "gen") == []
    assert not [p for p in ws.cache.root.rglob("*") if ".tmp-" in p.name]
    assert ws.run(scheduler="sync").ok
