"""SIGKILL at random moments during ``push`` and ``pull`` (the toy CLI in a subprocess): afterwards no store reads
complete, on the remote or in the cache, that differs from the store an uninterrupted copy gives, and an
uninterrupted rerun finishes the copy. The moments are stratified: one drawn in each of KILLS equal slices of the
uninterrupted copy's time, so few kills still reach every phase of it, from the first store to the last."""
from __future__ import annotations

import json
import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

from pipeline.remote import Remote
from tests.pipeline.helpers import REPO, complete_store_dirs, file_bytes, toy_workspace

KILLS = 8
SHAPES = {f"s{i:02d}": 150 + 10 * i for i in range(5)}
STARTUP_S = 0.35  # the interpreter and imports, before a store is touched


def _complete_entries(remote: Path) -> dict[str, bytes]:
    """stage/name -> bytes of every entry on a folder remote and of the archive each names (what reads complete)."""
    out = {}
    for entry in sorted(remote.glob("stores/*/*.json")):
        name = f"{entry.parent.name}/{entry.name}"
        out[name] = entry.read_bytes()
        archive = entry.with_name(json.loads(entry.read_bytes())["archive"]["name"])
        out[name + ":archive"] = archive.read_bytes()  # an entry is only ever written after its archive
    return out


def _cache_stores(root: Path) -> dict[str, dict[str, bytes]]:
    return {f"{stage}/{p.name}": file_bytes(p) for stage in ("gen", "double", "total")
            for p in complete_store_dirs(root, stage)}


def _start(args: list[str]) -> subprocess.Popen:
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    return subprocess.Popen([sys.executable, "-m", "tests.pipeline.toy", *args], cwd=REPO, env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)


def _timed(args: list[str]) -> float:
    started = time.monotonic()
    proc = _start(args)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 0, err
    return time.monotonic() - started


def _kill_in_slice(args: list[str], within: float, slice_: int, rng: random.Random) -> None:
    """Start the command and SIGKILL it at a moment drawn in slice ``slice_`` of KILLS between start-up and
    ``within`` seconds."""
    start = min(STARTUP_S, within / 2)
    width = (within - start) / KILLS
    proc = _start(args)
    time.sleep(start + width * (slice_ + rng.random()))
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=60)


def test_sigkill_during_push_and_pull_leaves_nothing_complete_that_differs(tmp_path):
    source = toy_workspace(tmp_path / "src", shapes=SHAPES)
    assert source.run(scheduler="sync", params={"gen": {"rows": 40}}).ok
    manifest = ["--manifest", str(tmp_path / "src" / "toy.yaml"), "--dataset", "t", "-p", "gen.rows=40"]
    reference = tmp_path / "reference"
    push_s = _timed(["push", str(reference), "--cache", str(source.cache.root), *manifest])
    expected_remote = _complete_entries(reference)
    assert len(expected_remote) == 2 * (2 * len(SHAPES) + 1)
    rng = random.Random(25)

    remote = tmp_path / "remote"
    for slice_ in range(KILLS):
        _kill_in_slice(["push", str(remote), "--cache", str(source.cache.root), *manifest], push_s, slice_, rng)
        seen = _complete_entries(remote)
        assert all(expected_remote[name] == data for name, data in seen.items())
    _timed(["push", str(remote), "--cache", str(source.cache.root), *manifest])
    assert _complete_entries(remote) == expected_remote

    expected_cache = _cache_stores(source.cache.root)
    dest = tmp_path / "dest"
    pull_s = _timed(["pull", str(remote), "--cache", str(tmp_path / "timing"), *manifest])
    partial = 0
    for slice_ in range(KILLS):
        _kill_in_slice(["pull", str(remote), "--cache", str(dest), *manifest], pull_s, slice_, rng)
        seen = _cache_stores(dest)
        partial += 0 < len(seen) < len(expected_cache)
        assert all(expected_cache[name] == data for name, data in seen.items())
    assert partial > 0, (push_s, pull_s)  # some kills did land mid-pull
    _timed(["pull", str(remote), "--cache", str(dest), *manifest])
    assert _cache_stores(dest) == expected_cache
    pulled = toy_workspace(tmp_path / "src", shapes=SHAPES)
    pulled.cache = type(pulled.cache)(dest)
    assert {i.action for i in pulled.plan(params={"gen": {"rows": 40}})} == {"reuse"}
    assert pulled.verify().corrupt == []
    assert Remote(remote).has("total", next(i.key for i in pulled.plan(params={"gen": {"rows": 40}})
                                                 if i.unit.stage == "total"))
