"""Where a cache folder ``<root>`` keeps one unit's store (``<root>/stores/<stage>/<key>.zarr``) and its lock
(``<root>/locks/<key>.lock``), and the lock itself: what both the cache (pipeline.cache, the whole layout) and a
store's reader (pipeline.store, which sets a damaged store aside under that lock) need, so it lies below both."""
from __future__ import annotations

from pathlib import Path

from filelock import FileLock, Timeout

from pipeline.errors import ENVIRONMENT_ERRNOS, EnvironmentFault, refused_because


def refusal(folder: Path, exc: OSError) -> EnvironmentFault:
    """The one line for the machine refusing a write under ``folder``."""
    return EnvironmentFault(f"{folder}: {refused_because(exc)} ({exc.strerror or exc}); computing needs a writable "
                            f"cache with free space (--cache DIR), while plan, status and inspect only read")


class UnitLock:
    """One unit key's lock (a ``FileLock``) whose refusal by the machine is an EnvironmentFault, not an OSError."""

    def __init__(self, path: Path):
        self.path = path
        self._lock = FileLock(str(path))

    def acquire(self, timeout: float = -1) -> None:
        """Block (or wait ``timeout`` seconds: filelock.Timeout) until held; EnvironmentFault if it cannot be made."""
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._lock.acquire(timeout=timeout)
        except Timeout:
            raise
        except OSError as exc:
            if exc.errno in ENVIRONMENT_ERRNOS:
                raise refusal(self.path.parent, exc) from None
            raise

    def release(self) -> None:
        self._lock.release()

    def __enter__(self) -> "UnitLock":
        self.acquire()
        return self

    def __exit__(self, *exc_info) -> None:
        self.release()


def store_path(root: Path, stage: str, key: str) -> Path:
    """The store of unit ``key`` of ``stage`` in the cache folder ``root``."""
    return root / "stores" / stage / f"{key}.zarr"


def unit_lock(root: Path, key: str) -> UnitLock:
    """The lock of unit ``key`` in the cache folder ``root``."""
    return UnitLock(root / "locks" / f"{key}.lock")


def cache_root(store: Path) -> Path | None:
    """The cache folder (resolved) holding the store at ``store`` (``<root>/stores/<stage>/<key>.zarr``); None for one
    elsewhere."""
    store = Path(store)
    if len(store.parents) >= 3 and store.parent.parent.name == "stores":
        return Path(store.parents[2]).resolve()
    return None
