"""Error families and the exit code of each, shared by the runner and the CLI.

``EXIT_CODES`` gives each class its exit code and ``EXIT_MEANINGS`` its one-line meaning (``normals --help``
prints them as a table).
"""
from __future__ import annotations

import errno

EXIT_CODES = {"ok": 0, "input": 1, "setup": 2, "environment": 3, "internal": 4, "interrupted": 130}
EXIT_MEANINGS = {
    "ok": "everything asked for is complete",
    "input": "a unit's input is malformed or a store is damaged (the other units finished)",
    "setup": "the command cannot start: bad flag, manifest, parameter or dataset",
    "environment": "the machine refused: disk full, permission denied, read-only cache, file size limit",
    "internal": "a bug of ours: traceback in <cache>/logs/errors.log, printed with --debug",
    "interrupted": "Ctrl-C or SIGTERM; nothing half-written is left that reads as complete",
}
# when units fail for several reasons, the run exits with the most serious class
SEVERITY = ("input", "environment", "internal", "interrupted")


class SetupError(Exception):
    """The command cannot start: a bad flag, manifest, parameter or dataset. Its text is one line for the user."""


class InputError(Exception):
    """A unit's input is malformed. Its text is one line naming the file, the line where known, and the problem."""


class StoreError(Exception):
    """A store is missing, incomplete, mismatched or corrupt, so it must not be read."""


class SetAside(StoreError):
    """A store was found damaged as it was read and has been set aside: recomputing its unit replaces it."""


class EnvironmentFault(Exception):
    """The machine refused an operation that would succeed elsewhere (disk full, permissions, read-only folder,
    file size limit). Its text is one line naming the path and the problem."""


# ENOTDIR: a file where the cache or an output expects a folder, which the machine's state decides, not our code
ENVIRONMENT_ERRNOS = frozenset({errno.ENOSPC, errno.EDQUOT, errno.EROFS, errno.EACCES, errno.EPERM, errno.EFBIG,
                                errno.EMFILE, errno.ENFILE, errno.ENOMEM, errno.ENOTDIR})


def refused_because(exc: OSError) -> str:
    """What the machine's refusal ``exc`` means for a cache: ``read-only cache``, ``disk full`` or ``cannot write``."""
    if exc.errno in (errno.EROFS, errno.EACCES, errno.EPERM):
        return "read-only cache"
    if exc.errno in (errno.ENOSPC, errno.EDQUOT):
        return "disk full"
    return "cannot write"


def classify(exc: BaseException) -> str:
    """The class of ``exc``: one of the keys of EXIT_CODES other than ``ok``."""
    if isinstance(exc, (KeyboardInterrupt, SystemExit)):
        return "interrupted"
    if isinstance(exc, SetupError):
        return "setup"
    if isinstance(exc, (InputError, StoreError)):
        return "input"
    if isinstance(exc, EnvironmentFault):
        return "environment"
    if isinstance(exc, OSError) and exc.errno in ENVIRONMENT_ERRNOS:
        return "environment"
    if isinstance(exc, MemoryError):
        return "environment"
    return "internal"


def describe(exc: BaseException) -> str:
    """One line for the user: the message of our own errors, ``path: problem`` for an OS refusal, and the type and
    text of anything else (an internal error)."""
    kind = classify(exc)
    if isinstance(exc, OSError) and kind == "environment":
        problem = exc.strerror or str(exc)
        return f"{exc.filename}: {problem}" if exc.filename is not None else problem
    if isinstance(exc, MemoryError):
        return "out of memory"
    if kind == "internal":
        text = str(exc).splitlines()[0] if str(exc) else ""
        return f"internal error {type(exc).__name__}" + (f": {text}" if text else "")
    return " ".join(str(exc).split("\n"))


def worst(kinds) -> str:
    """The most serious of failure classes ``kinds`` (``ok`` when there are none)."""
    present = set(kinds)
    ranked = [k for k in SEVERITY if k in present]
    return ranked[-1] if ranked else "ok"
