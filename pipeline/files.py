"""Reading and writing the user's files: regular files only, reads bounded in size, writes whole or not at all.

``read_regular(path, error, expected=..., limit=...)`` -> the file's bytes. A FIFO would block the read forever and a
device (a link to /dev/zero) would fill memory, so the kind is checked on the opened descriptor (no race between a
check and the open; ``O_NONBLOCK`` keeps a FIFO's open from waiting for a writer) and anything but a regular file is
refused before a byte is read. ``limit`` bounds what a small file (a list, a manifest, a header) may hold.

``write_whole(targets, protect=...)`` writes a group of files (an ``.xyz`` and its ``.normals``) each to a
temporary beside its target and renames them into place only when all are written, with Ctrl-C and SIGTERM held
back during the renames, so an interrupt or a full disk leaves the old files or none, never a part. A target that
is one of the ``protect`` files (the command's inputs) is refused before anything is written.

Every error names the file; ``error`` is the class the caller's context gives a bad file (InputError for a unit's
input, SetupError for a manifest).
"""
from __future__ import annotations

import contextlib
import os
import signal
import stat
import threading
from collections.abc import Callable, Iterable, Mapping
from pathlib import Path
from typing import BinaryIO

from pipeline.errors import SetupError

_KINDS = ((stat.S_ISDIR, "a directory"), (stat.S_ISFIFO, "a FIFO (named pipe)"), (stat.S_ISCHR, "a character device"),
          (stat.S_ISBLK, "a block device"), (stat.S_ISSOCK, "a socket"))


def _kind(mode: int) -> str:
    return next((words for test, words in _KINDS if test(mode)), "not a regular file")


def not_regular(path: Path, expected: str = "a file") -> str | None:
    """``PATH: is a FIFO (named pipe) (expected a list file)`` (or no such file) when ``path`` is not a regular
    file (links followed); None when it is."""
    try:
        mode = os.stat(path).st_mode
    except FileNotFoundError:
        return f"{path}: no such file"
    except OSError as exc:
        return f"{path}: cannot read ({exc.strerror or exc})"
    return None if stat.S_ISREG(mode) else f"{path}: is {_kind(mode)} (expected {expected})"


def read_regular(path: Path, error: type[Exception], expected: str = "a file", limit: int | None = None) -> bytes:
    """The bytes of the regular file ``path``; ``error(one line)`` for anything else, or when it holds more than
    ``limit`` bytes (None: no bound)."""
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | os.O_CLOEXEC)
    except FileNotFoundError:
        raise error(f"{path}: no such file") from None
    except IsADirectoryError:
        raise error(f"{path}: is a directory (expected {expected})") from None
    except OSError as exc:
        raise error(f"{path}: cannot read ({exc.strerror or exc})") from None
    mode = os.fstat(fd).st_mode
    if not stat.S_ISREG(mode):
        os.close(fd)
        raise error(f"{path}: is {_kind(mode)} (expected {expected})")
    with open(fd, "rb", closefd=True) as fh:
        data = fh.read() if limit is None else fh.read(limit + 1)
    if limit is not None and len(data) > limit:
        raise error(f"{path}: larger than {_size(limit)} (expected {expected})")
    return data


def _size(limit: int) -> str:
    return f"{limit >> 20} MiB" if limit >= 1 << 20 else f"{limit >> 10} KiB" if limit >= 1 << 10 else f"{limit} B"


def refuse_overwriting(targets: Iterable[Path], protect: Iterable[Path], flag: str = "--out") -> None:
    """SetupError when a target is one of the ``protect`` files (the same file, by any path or link)."""
    inputs = [Path(p) for p in protect if Path(p).exists()]
    for target in map(Path, targets):
        if not target.exists():
            continue
        for source in inputs:
            if os.path.samefile(target, source):
                raise SetupError(f"{flag} {target}: is the input file {source}; give another output name")


def write_whole(targets: Mapping[Path, Callable[[BinaryIO], object]], protect: Iterable[Path] = ()) -> list[Path]:
    """Write each ``targets[path](fh)`` into a temporary beside ``path``, then rename every one into place; returns
    the paths. On any failure (an OS refusal, an interrupt) every temporary is removed and no target is touched; an
    OSError without a file name gets the target's."""
    refuse_overwriting(targets, protect)
    temporaries: dict[Path, Path] = {}
    try:
        for path, write in targets.items():
            path = Path(path)
            tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
            temporaries[path] = tmp
            try:
                with open(tmp, "wb") as fh:
                    write(fh)
            except OSError as exc:
                if exc.filename is None:
                    raise OSError(exc.errno, exc.strerror, str(path)) from None
                raise
        with _signals_held():
            for path, tmp in temporaries.items():
                os.replace(tmp, path)
    except BaseException:
        for tmp in temporaries.values():
            with contextlib.suppress(OSError):
                tmp.unlink(missing_ok=True)
        raise
    return list(temporaries)


@contextlib.contextmanager
def _signals_held():
    """Ctrl-C and SIGTERM wait until the block ends (the renames of a group: microseconds), so a group is never
    renamed in part. Python runs signal handlers in the main thread whichever thread the signal reached, so the
    handlers are swapped for a recorder and what arrived is raised again after; off the main thread signals are
    not ours to handle."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    arrived: list[int] = []
    previous = {signum: signal.signal(signum, lambda received, frame: arrived.append(received))
                for signum in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for signum, handler in previous.items():
            signal.signal(signum, handler)
        for signum in arrived:
            signal.raise_signal(signum)
