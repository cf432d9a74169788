"""``push`` and ``pull``: copy a selection's complete stores between the cache and a remote (pipeline.remote).

The selection is run's (``--dataset``, ``-p``, ``--only``) narrowed by ``--stage``; each unit's store is pushed if
it is complete here and not on the remote, pulled if it is on the remote and not complete here, and left alone
otherwise. What was copied is one stdout line per store; a store refused on arrival is one stderr line naming it
and the exit class input (1) once the others are done; a remote that cannot be reached is one line and exit class
environment (3).
"""
from __future__ import annotations

import sys
import time
from collections import Counter
from collections.abc import Mapping, Sequence
from typing import Any, Literal

from pipeline.api import Transfer, Workspace
from pipeline.errors import EXIT_CODES, SetupError
from pipeline.remote import REMOTE_ENV, Remote

VERBS = {"push": "pushed", "pull": "pulled"}


def _store_bytes(ws: Workspace, transfer: Transfer) -> int:
    path = ws.cache.store_path(transfer.item.unit.stage, transfer.item.key)
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file())


def transfer_command(ws: Workspace, direction: Literal["push", "pull"], remote: str | None,
                     datasets: Sequence[str] | None, only: Sequence[str], params: Mapping[str, Mapping[str, Any]],
                     stages: Sequence[str] | None, quiet: bool = False) -> int:
    """Run one push or pull for the CLI and print its lines; the exit code."""
    target = Remote(remote) if remote else ws.remote
    if target is None:
        raise SetupError(f"{direction}: no remote given and none configured (a folder or URL argument, "
                         f"${REMOTE_ENV}, or 'remote:' in a datasets file)")
    started = time.monotonic()
    moved_bytes = 0

    def done(transfer: Transfer) -> None:
        nonlocal moved_bytes
        if transfer.outcome == VERBS[direction]:
            size = _store_bytes(ws, transfer)
            moved_bytes += size
            if not quiet:
                print(f"{transfer.outcome} {transfer.item.unit} ({transfer.item.unit.stage} store "
                      f"{transfer.item.key[:12]}, {size / 1e6:.2f} MB)")
        elif transfer.outcome == "refused":
            print(f"refused {transfer.item.unit}: {transfer.error}", file=sys.stderr)

    results = ws.transfer(direction, target, datasets, only, params, stages, on_done=done)
    counts = Counter(t.outcome for t in results)
    where = "here" if direction == "push" else "on the remote"
    parts = [f"{counts[VERBS[direction]]} stores {VERBS[direction]} ({moved_bytes / 1e6:.2f} MB)",
             f"{counts['present']} already {'on the remote' if direction == 'push' else 'here'}",
             f"{counts['absent']} not {where}"]
    if counts["refused"]:
        parts.append(f"{counts['refused']} refused")
    if not quiet:
        print(", ".join(parts) + f" in {time.monotonic() - started:.1f} s ({target})")
    return EXIT_CODES["input"] if counts["refused"] else EXIT_CODES["ok"]
