"""The ``normals`` command's entry point: it takes over Ctrl-C and SIGTERM before the application's imports (numpy,
scipy, zarr, pandas: about 1 s on 2 cores; torch and dask load later, when a command computes), so a signal at any
moment ends the command with exit 130 and one line instead of an import traceback."""
from __future__ import annotations

import os
import signal
import sys


def main() -> int:
    from pipeline.interrupts import CANCELLED, EXIT_CODE, exit_at_once, install

    install()
    try:
        from stages.app import main as app_main

        code = app_main()
    except KeyboardInterrupt:  # a signal during the imports, before the CLI's own error boundary exists
        _interrupted(EXIT_CODE)
    except Exception:
        # A signal inside a C extension's import can surface as that import's own error (numpy reports an
        # ImportError "PyCapsule_Import could not import module 'datetime'"): the cause is the signal.
        if CANCELLED.is_set():
            _interrupted(EXIT_CODE)
        raise
    # The command is done and its output written: a signal during the interpreter's shutdown (joining the thread
    # pools) would otherwise end the process by SIGINT (status -2, 1 of 8 runs of the kill campaign); it ends it
    # at once with the command's own status instead.
    signal.signal(signal.SIGINT, lambda signum, frame: exit_at_once(code))
    signal.signal(signal.SIGTERM, lambda signum, frame: exit_at_once(code))
    return code


def _interrupted(status: int) -> None:
    print("normals: interrupted", file=sys.stderr)
    sys.stderr.flush()
    # Returning is not enough: after a KeyboardInterrupt inside these imports CPython sometimes exits by re-raising
    # SIGINT (status -2 in 3 of 8 runs of tests/stages/test_command.py although 130 was returned). Nothing has been
    # written yet, so nothing is lost by skipping the interpreter's shutdown.
    os._exit(status)


if __name__ == "__main__":
    sys.exit(main())
