"""The ``normals`` command's entry point: it takes over Ctrl-C and SIGTERM before the application's imports (numpy,
scipy, zarr, pandas: about 1 s on 2 cores; torch and dask load later, when a command computes), so a signal at any
moment ends the command with exit 130 and one line instead of an import traceback."""
from __future__ import annotations

import os
import sys


def main() -> int:
    from pipeline.interrupts import EXIT_CODE, install

    install()
    try:
        from stages.app import main as app_main

        return app_main()
    except KeyboardInterrupt:  # a signal during the imports, before the CLI's own error boundary exists
        print("normals: interrupted", file=sys.stderr)
        sys.stderr.flush()
        # Returning is not enough: after a KeyboardInterrupt inside these imports CPython sometimes exits by
        # re-raising SIGINT (status -2 in 3 of 8 runs of tests/stages/test_command.py although 130 was returned).
        # Nothing has been written yet, so nothing is lost by skipping the interpreter's shutdown.
        os._exit(EXIT_CODE)


if __name__ == "__main__":
    sys.exit(main())
