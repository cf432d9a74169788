"""Error families the CLI maps to exit codes: set-up errors stop before any unit runs (exit 2), unit errors fail
one unit while others finish (exit 1)."""
from __future__ import annotations


class SetupError(Exception):
    """The command cannot start: a bad flag, manifest, parameter or dataset. Its text is one line for the user."""


class InputError(Exception):
    """A unit's input is malformed. Its text is one line naming the file, the line where known, and the problem."""


class StoreError(Exception):
    """A store is missing, incomplete, mismatched or corrupt, so it must not be read."""
