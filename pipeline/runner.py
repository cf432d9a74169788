"""Executes a plan through dask: ``sync``, ``threads``, ``processes`` or a dask.distributed scheduler address.

Each unit that must run is one task. A task takes the unit's lock, reuses a store another run completed meanwhile,
or computes, publishes atomically and records the unit's provenance. Without ``keep_going`` the first failure stops
the run; with it, a failure only skips the units downstream of it.

Ctrl-C or SIGTERM (``pipeline.interrupts``) stops a run: no new unit starts, the threads scheduler's units stop at
their next ``check_interrupted`` (the runner waits up to ``STOP_WAIT_S`` for them), the processes scheduler's
workers are killed (and die by themselves if this process is killed), and KeyboardInterrupt reaches the caller.
An interrupted unit publishes nothing: its store's temporary sibling is removed (or, after a kill, left under a
name that never reads as complete). Local workers get max(1, cores // workers) torch intra-op threads unless the
user set OMP_NUM_THREADS / MKL_NUM_THREADS.
"""
from __future__ import annotations

import multiprocessing
import os
import shutil
import threading
import time
import traceback
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from pipeline.cache import Cache
from pipeline.context import Context
from pipeline.datasets import DatasetView
from pipeline.errors import SetAside, SetupError, classify, describe
from pipeline.graph import PlanItem
from pipeline.interrupts import (
    cancel,
    cores,
    handling_signals,
    init_worker_process,
    sharing_cores,
    use_threads,
    worker_share,
    worker_threads,
)
from pipeline.remote import Remote
from pipeline.stage import Pipeline
from pipeline.store import publish

# after an interrupt, how long the threads scheduler waits for its running units to reach a check
STOP_WAIT_S = 1.0


class _Running:
    """How many units this process is executing, so an interrupted run can wait for them to stop."""

    def __init__(self) -> None:
        self._count = 0
        self._changed = threading.Condition()

    def __enter__(self) -> None:
        with self._changed:
            self._count += 1

    def __exit__(self, *exc) -> None:
        with self._changed:
            self._count -= 1
            self._changed.notify_all()

    def wait_idle(self, timeout: float) -> bool:
        """True once no unit runs; False if some still do after ``timeout`` seconds."""
        with self._changed:
            return self._changed.wait_for(lambda: self._count == 0, timeout)


RUNNING = _Running()


@dataclass
class UnitResult:
    """How one unit ended: status is computed, pulled (fetched from the remote), reused, unneeded (its store is
    missing and no result needs it), failed, skipped (upstream failed) or not run.

    kind: for a failed unit, its class in ``pipeline.errors.EXIT_CODES`` (input, environment, internal); error: one
    line for the user; traceback: kept for an internal error only (the CLI shows it under ``--debug``); set_aside:
    it failed on an input found damaged and set aside, so recomputing that input and then this unit may succeed."""

    unit: Any
    key: str
    status: str
    seconds: float = 0.0
    error: str | None = None
    traceback: str | None = None
    kind: str | None = None
    set_aside: bool = False


class UnitFailed(Exception):
    """Raised by a task when a unit fails and the run is not ``--keep-going``; carries the UnitResult."""

    def __init__(self, result: UnitResult):
        super().__init__(result)
        self.result = result


@dataclass
class UnitTask:
    """Everything a worker needs to execute one unit (picklable)."""

    item: PlanItem
    view: DatasetView
    pipeline: Pipeline
    cache_root: Path
    keep_going: bool
    remote: str | None = None


@dataclass
class RunReport:
    """Every unit's result; ``recovered``: the failures on a damaged input that a later pass of the run redid."""

    results: list[UnitResult] = field(default_factory=list)
    recovered: list[UnitResult] = field(default_factory=list)

    @property
    def failures(self) -> list[UnitResult]:
        return [r for r in self.results if r.status == "failed"]

    @property
    def ok(self) -> bool:
        return all(r.status in ("computed", "pulled", "reused", "unneeded") for r in self.results)

    def counts_by_stage(self) -> dict[str, Counter]:
        out: dict[str, Counter] = {}
        for r in self.results:
            out.setdefault(r.unit.stage, Counter())[r.status] += 1
        return out


def execute_unit(task: UnitTask, dep_results: list[UnitResult]) -> UnitResult:
    """Run one unit: under its lock, reuse a complete store or compute and publish one."""
    item, start = task.item, time.perf_counter()
    blocked = [r for r in dep_results if r.status not in ("computed", "pulled", "reused")]
    if blocked:
        return UnitResult(item.unit, item.key, "skipped", error=f"upstream {blocked[0].unit} {blocked[0].status}")
    stage = task.pipeline.stage(item.unit.stage)
    cache = Cache(task.cache_root)
    error = tb = kind = None
    status, set_aside = "failed", False
    try:
        with RUNNING, cache.lock(item.key):
            if cache.damage(stage.name, item.key) is not None:
                cache.quarantine(stage.name, item.key)  # a chunk deleted or truncated: recompute, keep it aside
            if not item.forced and cache.is_complete(stage.name, item.key):
                status = "reused"
            elif item.action == "pull":
                remote = Remote(task.remote)
                status = "pulled" if remote.pull(stage.name, cache.store_path(stage.name, item.key), item.key) \
                    else "reused"
            else:
                kinds = {kind: tuple(task.pipeline.providers(kind, stage.name)) for kind in stage.reads}
                ctx = Context(task.view, item.unit.member, item.params, cache.root, item.deps, stage.name, item.key,
                              kinds)
                result = stage.compute(ctx, item.params)
                publish(cache.store_path(stage.name, item.key), item.key, stage.name, stage.outputs,
                        result.arrays, result.attrs, replace=item.forced)
                shutil.rmtree(cache.workdir(stage.name, item.key), ignore_errors=True)
                status = "computed"
            cache.write_unit_record(item.unit.dataset, stage.name, item.unit.member,
                                    {"key": item.key, "provenance": item.provenance})
    except Exception as exc:  # one unit's failure, whatever its class, must not hide the others' results
        kind, error = classify(exc), describe(exc)
        if item.action == "pull":
            error += " (--no-remote computes it here instead)"
        tb = traceback.format_exc() if kind == "internal" else None
        set_aside = isinstance(exc, SetAside)
    outcome = UnitResult(item.unit, item.key, status if error is None else "failed",
                         time.perf_counter() - start, error, tb, kind, set_aside)
    if error is not None and not task.keep_going:
        raise UnitFailed(outcome)
    return outcome


def _task_name(item: PlanItem) -> str:
    """The dask key of a unit's task (``UnitFailed`` handling rebuilds it from a result the same way)."""
    return f"unit-{item.key}-{item.unit}"


def build_graph(plan: list[PlanItem], views: dict[str, DatasetView], pipeline: Pipeline, cache: Cache,
                keep_going: bool, remote: str | None = None) -> tuple[dict, list[str]]:
    """A dask graph with one task per unit to run or pull (from ``remote``); its arguments are the results of the
    upstream tasks."""
    to_run = {item.unit: item for item in plan if item.action in ("run", "pull")}
    graph: dict[str, Any] = {}
    for item in to_run.values():
        dep_names = sorted({_task_name(to_run[u]) for by_member in item.deps.values() for u, _ in by_member.values()
                            if u in to_run})
        task = UnitTask(item, views[item.unit.dataset], pipeline, cache.root, keep_going, remote)
        graph[_task_name(item)] = (execute_unit, task, dep_names)
    return graph, [_task_name(item) for item in to_run.values()]


def run_plan(plan: list[PlanItem], views: dict[str, DatasetView], pipeline: Pipeline, cache: Cache,
             scheduler: str = "threads", workers: int | None = None, keep_going: bool = False,
             on_done=None, remote: str | None = None) -> RunReport:
    """Execute ``plan``, pulling its ``pull`` units from ``remote`` (a ``Remote.location``); ``on_done(result)`` is
    called in this process as each unit finishes (progress bars)."""
    report = RunReport()
    for item in plan:
        if item.action == "reuse":
            cache.write_unit_record(item.unit.dataset, item.unit.stage, item.unit.member,
                                    {"key": item.key, "provenance": item.provenance})
            report.results.append(UnitResult(item.unit, item.key, "reused"))
        elif item.action == "skip":
            report.results.append(UnitResult(item.unit, item.key, "unneeded"))
    if any(item.action == "pull" for item in plan) and remote is None:
        raise SetupError("the plan pulls units but names no remote")
    graph, names = build_graph(plan, views, pipeline, cache, keep_going, remote)
    done: dict[str, UnitResult] = {}

    def finished(name: str, result: UnitResult) -> None:
        done[name] = result
        if on_done is not None:
            on_done(result)

    if names:
        try:
            with handling_signals():
                try:
                    if scheduler in ("sync", "threads", "processes"):
                        _run_local(graph, names, scheduler, workers, finished, cache)
                    else:
                        _run_distributed(graph, names, scheduler, finished)
                except KeyboardInterrupt:
                    cancel()  # whichever way it came (signal, a worker's check, the caller), every unit stops
                    raise
        except UnitFailed as exc:
            finished(f"unit-{exc.result.key}-{exc.result.unit}", exc.result)
    by_name = {_task_name(item): item for item in plan if item.action in ("run", "pull")}
    for name, item in by_name.items():
        report.results.append(done.get(name) or UnitResult(item.unit, item.key, "not run",
                                                           error="stopped after the first failure"))
    return report


def _run_local(graph: dict, names: list[str], scheduler: str, workers: int | None, finished, cache: Cache) -> None:
    import dask
    from dask.callbacks import Callback

    def posttask(key, result, dsk, state, worker_id):
        if key in graph:
            finished(key, result)

    with Callback(posttask=posttask):
        if scheduler == "sync":
            dask.get(graph, names)
        elif scheduler == "threads":
            _run_threads(graph, names, workers or cores())
        else:
            _run_processes(graph, names, workers or cores(), cache)


def _run_threads(graph: dict, names: list[str], workers: int) -> None:
    """dask's threaded scheduler on a pool of this run's own, so an interrupt can drop its queued units."""
    import dask.threaded

    threads = worker_threads(workers)
    previous = use_threads(threads) if threads is not None else None
    pool = dask.threaded.ContextAwareThreadPoolExecutor(workers)
    try:
        with sharing_cores(workers):
            dask.threaded.get(graph, names, pool=pool)
    except KeyboardInterrupt:
        pool.shutdown(wait=False, cancel_futures=True)
        # running units stop at their next check_interrupted; one that never checks is left behind
        RUNNING.wait_idle(STOP_WAIT_S)
        raise
    except BaseException:
        pool.shutdown(wait=True, cancel_futures=True)  # a failure: finish the running units, start no more
        raise
    else:
        pool.shutdown(wait=True)
    finally:
        if previous is not None:
            use_threads(previous)


def _run_processes(graph: dict, names: list[str], workers: int, cache: Cache) -> None:
    """dask's multiprocessing scheduler on a pool of this run's own: its workers die with this process, and an
    interrupt kills them instead of waiting for their units."""
    from concurrent.futures import ProcessPoolExecutor
    from functools import partial

    import dask.multiprocessing

    # dask sets this itself for the pools it creates: task names must hash the same in every worker
    if os.environ.get("PYTHONHASHSEED") in (None, "0"):
        os.environ["PYTHONHASHSEED"] = "6640"
    initializer = partial(dask.multiprocessing.initialize_worker_process,
                          user_initializer=partial(init_worker_process, os.getpid(), worker_threads(workers),
                                                   worker_share(workers), multiprocessing.get_start_method()))
    pool = ProcessPoolExecutor(workers, mp_context=dask.multiprocessing.get_context(), initializer=initializer)
    try:
        dask.multiprocessing.get(graph, names, pool=pool)
    except KeyboardInterrupt:
        _kill_workers(pool, cache)
        raise
    except BaseException:
        pool.shutdown(wait=True, cancel_futures=True)
        raise
    else:
        pool.shutdown(wait=True)


def _kill_workers(pool, cache: Cache) -> None:
    """SIGKILL a process pool's workers, drop its queue and remove the temporary stores the workers left."""
    # ProcessPoolExecutor has no public way to stop running work; its worker table is the only handle on them
    processes = list(pool._processes.values())
    manager = pool._executor_manager_thread
    for process in processes:
        process.kill()
    for process in processes:
        process.join(STOP_WAIT_S)
    pool.shutdown(wait=False, cancel_futures=True)
    if manager is not None:
        # the pool's manager thread closes its wake-up pipe as it sees the dead workers; left running, that races the
        # interpreter's exit hook writing to the same pipe (a "Bad file descriptor" traceback after the run, CPython
        # 3.11), so it is given the time to finish first
        manager.join(STOP_WAIT_S)
    for process in processes:
        for tmp in (cache.root / "stores").glob(f"*/*.zarr.tmp-{process.pid}-*"):
            shutil.rmtree(tmp, ignore_errors=True)


def _run_distributed(graph: dict, names: list[str], address: str, finished) -> None:
    from distributed import Client, as_completed

    try:
        client = Client(address, timeout="10s", set_as_default=False)
    except OSError as exc:
        raise SetupError(f"--scheduler {address}: cannot connect to a dask scheduler ({exc})") from None
    with client, client.as_current():
        futures = client.get(graph, names, sync=False)
        name_of = {f.key: n for f, n in zip(futures, names)}
        try:
            for future in as_completed(futures):
                finished(name_of[future.key], future.result())
        except (UnitFailed, KeyboardInterrupt):
            client.cancel(futures)
            raise
