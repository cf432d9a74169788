"""Error families and the exit code of each, shared by the runner and the CLI.

| class         | exit | what it means                                                                        |
|---------------|------|--------------------------------------------------------------------------------------|
| ok            | 0    | everything asked for is complete                                                     |
| input         | 1    | a unit's input is malformed or a store is damaged; the other units finished          |
| setup         | 2    | the command cannot start: a bad flag, manifest, parameter or dataset                 |
| environment   | 3    | the machine refused: disk full, permission denied, read-only cache, file size limit  |
| internal      | 4    | a bug of ours: the one-line message says so, the traceback is behind ``--debug``     |
| interrupted   | 130  | Ctrl-C or SIGTERM: nothing half-written is left that reads as complete               |
"""
from __future__ import annotations

import errno

EXIT_CODES = {"ok": 0, "input": 1, "setup": 2, "environment": 3, "internal": 4, "interrupted": 130}
# when units fail for several reasons, the run exits with the most serious class
SEVERITY = ("input", "environment", "internal", "interrupted")


class SetupError(Exception):
    """The command cannot start: a bad flag, manifest, parameter or dataset. Its text is one line for the user."""


class InputError(Exception):
    """A unit's input is malformed. Its text is one line naming the file, the line where known, and the problem."""


class StoreError(Exception):
    """A store is missing, incomplete, mismatched or corrupt, so it must not be read."""


class EnvironmentFault(Exception):
    """The machine refused an operation that would succeed elsewhere (disk full, permissions, read-only folder,
    file size limit). Its text is one line naming the path and the problem."""


ENVIRONMENT_ERRNOS = frozenset({errno.ENOSPC, errno.EDQUOT, errno.EROFS, errno.EACCES, errno.EPERM, errno.EFBIG,
                                errno.EMFILE, errno.ENFILE, errno.ENOMEM})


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
