"""The one cross-process lock of navllm: an exclusive lock on a file.

Used by the stage cache (processes that need the same stage), the sweep (counting a sqlite
study's trials) and the sweeper's MLflow parent run (the first writer of a sqlite store).
It imports nothing of navllm, so any package may use it.

`filelock.FileLock` takes a `flock` on POSIX: processes on one machine always exclude each
other, but on NFS the lock holds across machines only where the server supports locking
(NFSv4, or v3 with lockd); elsewhere use a database storage for studies shared by machines.
"""
from __future__ import annotations

from pathlib import Path

from filelock import FileLock


def file_lock(path: str | Path) -> FileLock:
    """A lock on `path` (created, with its directory, if missing): `with file_lock(p): ...`."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    return FileLock(path)
