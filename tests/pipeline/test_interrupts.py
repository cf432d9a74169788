"""Ctrl-C, SIGTERM and a killed parent: a run stops within seconds on every local scheduler, exits 130, and leaves
no store of an interrupted unit that reads as complete; a processes run's workers die with their parent.

The runs are the toy CLI in a subprocess with a slow ``gen`` unit (a plain sleep, which never checks for
cancellation: the worst case). ``CLI`` is the toy CLI after ``pipeline.interrupts.install()``, the one line the
real CLI calls before its work; ``BARE`` is the toy CLI without it (the runner's own handling only).
"""
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from pipeline import interrupts
from tests.pipeline.helpers import REPO, complete_store_dirs, store_dirs

CLI = "import sys; from pipeline.interrupts import install; install(); from tests.pipeline import toy; " \
      "sys.exit(toy.main(sys.argv[1:]))"
BARE = "import sys; from tests.pipeline import toy; sys.exit(toy.main(sys.argv[1:]))"
# the contract is 2 s; the slack is for a loaded shared machine, the measured figure is printed
STOP_BOUND_S = 2.0 + 3.0
STARTUP_TIMEOUT_S = 60.0


def _start(tmp_path: Path, scheduler: str, code: str = CLI, sleep: float = 120.0) -> tuple[subprocess.Popen, Path]:
    """A toy run of three slow gen units on ``scheduler``; returns once a unit has begun computing."""
    manifest = tmp_path / "toy.yaml"
    manifest.write_text(json.dumps({"default": "t", "datasets": {"t": {"kind": "toy",
                                                                         "shapes": {"a": 10, "b": 20, "c": 30}}}}))
    log = tmp_path / "toy.log"
    env = {**os.environ, "PYTHONPATH": str(REPO), "TOY_LOG": str(log)}
    proc = subprocess.Popen([sys.executable, "-c", code, "run", "--cache", str(tmp_path / "cache"), "--manifest",
                             str(manifest), "--scheduler", scheduler, "--workers", "2", "--no-progress",
                             "-p", f"gen.sleep={sleep}"], cwd=REPO, env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + STARTUP_TIMEOUT_S
    while not (log.exists() and log.read_text().strip()):
        if proc.poll() is not None or time.monotonic() > deadline:
            proc.kill()
            pytest.fail(f"the run did not start a unit: {proc.communicate()}")
        time.sleep(0.05)
    return proc, tmp_path / "cache"


def _stop_seconds(proc: subprocess.Popen, *signals: signal.Signals) -> float:
    """Send ``signals`` (0.1 s apart) and return the seconds from the first to the process's exit."""
    sent = time.monotonic()
    for i, signum in enumerate(signals):
        if i:
            time.sleep(0.1)
        proc.send_signal(signum)
    try:
        proc.wait(STOP_BOUND_S + 30)
    except subprocess.TimeoutExpired:
        proc.kill()
        pytest.fail(f"still running {STOP_BOUND_S + 30} s after {signals}")
    return time.monotonic() - sent


@pytest.mark.parametrize("scheduler, code, signum", [
    ("sync", CLI, signal.SIGINT), ("threads", CLI, signal.SIGINT), ("processes", CLI, signal.SIGINT),
    ("threads", CLI, signal.SIGTERM), ("sync", BARE, signal.SIGINT), ("processes", BARE, signal.SIGTERM)],
    ids=["sync-int", "threads-int", "processes-int", "threads-term", "sync-int-bare", "processes-term-bare"])
def test_a_signal_stops_the_run_with_130_and_no_complete_store(tmp_path, scheduler, code, signum):
    proc, cache = _start(tmp_path, scheduler, code)
    seconds = _stop_seconds(proc, signum)
    out, err = proc.communicate()
    print(f"{scheduler} {signum.name}: exited {seconds:.2f} s after the signal")
    assert proc.returncode == 130, (out, err)
    assert seconds < STOP_BOUND_S
    assert complete_store_dirs(cache, "gen") == []
    assert "Traceback" not in err
    assert "leaked" not in err  # the resource tracker's word for a killed worker's semaphore


def test_a_second_ctrl_c_exits_130_at_once_instead_of_aborting(tmp_path):
    proc, cache = _start(tmp_path, "threads")
    seconds = _stop_seconds(proc, signal.SIGINT, signal.SIGINT)
    out, err = proc.communicate()
    print(f"threads, two SIGINTs: exited {seconds:.2f} s after the first")
    assert proc.returncode == 130, (out, err)
    assert seconds < STOP_BOUND_S
    assert complete_store_dirs(cache, "gen") == []


def _children(pid: int) -> list[int]:
    """Pids whose parent is ``pid`` (from /proc)."""
    out = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rpartition(")")[2].split()
        except OSError:
            continue
        if int(fields[1]) == pid:
            out.append(int(stat.parent.name))
    return out


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rpartition(")")[2].split()[0]
    except OSError:
        return False
    return state != "Z"


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
def test_workers_die_when_the_parent_of_a_processes_run_is_killed(tmp_path):
    proc, cache = _start(tmp_path, "processes")
    deadline = time.monotonic() + STARTUP_TIMEOUT_S
    while len(workers := [p for p in _children(proc.pid) if _alive(p)]) < 2 and time.monotonic() < deadline:
        time.sleep(0.05)
    assert len(workers) >= 2, "the pool's workers did not start"
    proc.kill()
    proc.wait()
    deadline = time.monotonic() + 10
    while any(_alive(p) for p in workers) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not any(_alive(p) for p in workers)
    assert complete_store_dirs(cache, "gen") == []


def test_an_interrupted_unit_publishes_nothing_and_its_temporary_is_gone(tmp_path, monkeypatch):
    """The run is interrupted while a unit's store is being written: the API run raises KeyboardInterrupt and the
    stage's store folder holds neither a complete store nor a temporary."""
    from pipeline import runner
    from tests.pipeline.helpers import toy_workspace

    ws = toy_workspace(tmp_path, shapes={"a": 10})
    real_publish = runner.publish

    def publish_interrupted(final, key, stage, outputs, arrays, attrs, **kwargs):
        interrupts.cancel()
        return real_publish(final, key, stage, outputs, _Interrupting(arrays, final), attrs, **kwargs)

    monkeypatch.setattr(runner, "publish", publish_interrupted)
    with pytest.raises(KeyboardInterrupt):
        ws.run(only=["gen"], scheduler="sync")
    assert store_dirs(ws.cache.root, "gen") == []
    interrupts.CANCELLED.clear()


class _Interrupting(dict):
    """Arrays whose reading checks for cancellation once the store's temporary exists, as a unit's loop would."""

    def __init__(self, arrays, final: Path):
        super().__init__(arrays)
        self.final = final

    def __getitem__(self, name):
        if any(self.final.parent.glob(f"{self.final.name}.tmp-*")):
            interrupts.check_interrupted()
        return super().__getitem__(name)


def test_workers_share_the_cores_unless_the_user_chose_a_thread_count(monkeypatch):
    for variable in interrupts.USER_THREAD_VARIABLES:
        monkeypatch.delenv(variable, raising=False)
    monkeypatch.setattr(interrupts, "cores", lambda: 8)
    assert [interrupts.worker_threads(w) for w in (1, 2, 3, 8, 16)] == [8, 4, 2, 1, 1]
    monkeypatch.setenv("OMP_NUM_THREADS", "3")
    assert interrupts.worker_threads(2) is None


def test_a_units_own_pools_get_the_runs_share_of_the_cores_whatever_the_user_set_for_torch(monkeypatch):
    from pipeline import runner

    monkeypatch.setattr(interrupts, "cores", lambda: 8)
    monkeypatch.setenv("OMP_NUM_THREADS", "3")
    seen = []
    runner._run_threads({"a": (lambda: seen.append(interrupts.unit_threads()),)}, ["a"], 4)
    assert seen == [2]
    assert interrupts.unit_threads() == 8  # outside a run: every core
