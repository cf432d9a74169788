"""Stopping a run on Ctrl-C or SIGTERM, and the CPU threads each worker of a run may use.

Cancellation: ``CANCELLED`` is one process-wide event. The first SIGINT or SIGTERM sets it and raises
KeyboardInterrupt in the main thread; long loops in stages call ``check_interrupted()``, which raises
``Interrupted`` (a KeyboardInterrupt) in whichever worker thread sees the event, so a threads-scheduler run stops
within one step of its slowest loop. A second signal exits at once with status 130 (``os._exit``: no interpreter
shutdown, which would wait for busy worker threads and, interrupted again, abort inside torch).

``install()`` is the command line's: it takes over SIGINT and SIGTERM for the whole process and arms, on the
first signal, a last resort that exits with 130 if the process is still alive ``HARD_EXIT_S`` later (a worker
thread stuck in a long call that never checks). Nothing half-written reads as complete after a hard exit, since a
store only becomes complete by the rename that ends its publication. Without ``install()`` (the Python API), a run
handles the signals only while it runs, and never exits the interpreter for a stuck thread.

Threads: ``worker_threads(workers)`` is max(1, cores // workers) torch / BLAS intra-op threads per worker, or
None when the user set OMP_NUM_THREADS or MKL_NUM_THREADS (then theirs stand); ``use_threads`` applies a count.
The threads scheduler's workers share one process, so they get one count; processes get theirs at start.
``unit_threads()`` is the same share for a stage's own thread pools (global sampling's blocks, the kNN queries),
whatever the user set for torch and BLAS: a unit that took every core beside the run's other workers would slow
them all, and its Python-heavy threads would fight theirs for the GIL.
"""
from __future__ import annotations

import multiprocessing
import os
import signal
import sys
import threading
from collections.abc import Iterator
from contextlib import contextmanager

CANCELLED = threading.Event()
EXIT_CODE = 130
# from the first signal to the forced exit when a worker does not stop (the contract is 2 s)
HARD_EXIT_S = 1.5
THREAD_VARIABLES = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS")
# the variables torch and BLAS read; any of the first two set by the user means the user chose
USER_THREAD_VARIABLES = THREAD_VARIABLES[:2]
_PR_SET_PDEATHSIG = 1

_state = {"installed": False, "signals": 0}
# the run's per-worker share of the cores (``unit_threads``); None outside a run
_share: dict[str, int | None] = {"threads": None}


class Interrupted(KeyboardInterrupt):
    """Raised by ``check_interrupted`` inside a unit when its run was interrupted."""


def check_interrupted() -> None:
    """Raise ``Interrupted`` if the run was interrupted; cheap enough for every step of a loop."""
    if CANCELLED.is_set():
        raise Interrupted("run interrupted")


def install() -> None:
    """Handle SIGINT and SIGTERM for the whole process (call once, from the main thread, before any work)."""
    _state["installed"] = True
    for signum in (signal.SIGINT, signal.SIGTERM):
        signal.signal(signum, _on_signal)


@contextmanager
def handling_signals() -> Iterator[None]:
    """For the duration of a run: a fresh ``CANCELLED``, and SIGINT / SIGTERM handled here unless ``install()``
    already does (only the main thread can set handlers; elsewhere the caller's handling stays)."""
    CANCELLED.clear()
    _state["signals"] = 0
    if _state["installed"] or threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = {s: signal.signal(s, _on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for signum, handler in previous.items():
            signal.signal(signum, handler)


def cancel() -> None:
    """Mark the run interrupted (the runner calls it when KeyboardInterrupt reaches it by any route) and, under
    ``install()``, arm the forced exit."""
    if CANCELLED.is_set():
        return
    CANCELLED.set()
    if _state["installed"]:
        timer = threading.Timer(HARD_EXIT_S, _exit_now, args=("workers did not stop",))
        timer.daemon = True
        timer.start()


def _on_signal(signum, frame) -> None:
    _state["signals"] += 1
    if _state["signals"] > 1:
        _exit_now("interrupted again")
    cancel()
    raise KeyboardInterrupt


def _exit_now(why: str) -> None:
    exit_at_once(EXIT_CODE, why)


def exit_at_once(code: int, why: str | None = None) -> None:
    """Flush stdout and stderr, say ``why`` on stderr if given, and end the process with ``code`` without the
    interpreter's shutdown (which waits for busy threads)."""
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError, RuntimeError):  # closed, or held by the thread this signal interrupted
            pass
    if why is not None:
        os.write(2, f"{why}: exiting now\n".encode())
    os._exit(code)


def cores() -> int:
    """CPU cores this process may run on (its affinity mask, which taskset and cgroup cpusets narrow)."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)


def worker_threads(workers: int) -> int | None:
    """Intra-op threads per worker for ``workers`` concurrent workers; None if the user set the count."""
    if any(os.environ.get(v) for v in USER_THREAD_VARIABLES):
        return None
    return worker_share(workers)


def worker_share(workers: int) -> int:
    """max(1, cores // workers): the threads each of ``workers`` concurrent workers may keep busy."""
    return max(1, cores() // max(1, workers))


def unit_threads() -> int:
    """Threads a unit's own pools may use: its run's ``worker_share`` (set by ``sharing_cores`` or a worker
    process's start), or every core outside a run (the Python API, a dask.distributed worker)."""
    return _share["threads"] or cores()


@contextmanager
def sharing_cores(workers: int) -> Iterator[None]:
    """Within the block, ``unit_threads()`` is ``worker_share(workers)`` (the threads scheduler's run)."""
    previous, _share["threads"] = _share["threads"], worker_share(workers)
    try:
        yield
    finally:
        _share["threads"] = previous


def use_threads(threads: int) -> int | None:
    """Set torch's intra-op threads to ``threads`` if torch is loaded; returns the previous count (None if torch is
    not loaded). Threads that have not yet run torch code start with this count."""
    torch = sys.modules.get("torch")
    if torch is None:
        return None
    previous = torch.get_num_threads()
    torch.set_num_threads(threads)
    return previous


def init_worker_process(parent: int, threads: int | None, share: int | None = None,
                        start_method: str | None = None) -> None:
    """Initializer of a processes-scheduler worker: die with the parent, leave Ctrl-C to it, take its threads
    (``threads`` for torch and BLAS, ``share`` for ``unit_threads``) and its multiprocessing start method.

    A terminal's Ctrl-C reaches the whole process group; the parent terminates the workers itself, so they ignore
    SIGINT instead of each printing a traceback. PR_SET_PDEATHSIG makes the kernel kill the worker when the
    parent dies, even by SIGKILL; where prctl is missing a thread watches the parent id instead.

    A spawned worker's default start method is spawn, under which every lock a library makes (numcodecs' Blosc
    mutex, on a worker's first chunk) is a named semaphore that only the worker's exit unlinks: the parent kills
    its workers on an interrupt, and the resource tracker then warns of each one as leaked. Under the parent's
    method (fork on Linux) such a lock is unlinked as soon as it is made, so a killed worker leaves none.
    """
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    if start_method is not None:
        multiprocessing.set_start_method(start_method, force=True)
    if not _kill_with_parent():
        threading.Thread(target=_watch_parent, args=(parent,), daemon=True).start()
    if os.getppid() != parent:  # the parent died before the kernel was told to watch it
        os._exit(EXIT_CODE)
    _share["threads"] = share
    if threads is not None:
        # read by torch and BLAS when the unit's imports load them, after this
        os.environ.update({variable: str(threads) for variable in THREAD_VARIABLES})
        use_threads(threads)


def _kill_with_parent() -> bool:
    if not sys.platform.startswith("linux"):
        return False
    import ctypes

    try:
        libc = ctypes.CDLL(None, use_errno=True)
        return libc.prctl(_PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0) == 0
    except (OSError, AttributeError):
        return False


def _watch_parent(parent: int) -> None:
    while os.getppid() == parent:
        threading.Event().wait(0.5)
    os._exit(EXIT_CODE)
