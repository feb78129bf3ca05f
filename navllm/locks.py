"""The one cross-process lock of navllm: an exclusive lock on a file.

Used by the stage cache (processes that need the same stage), the sweep (counting a sqlite
study's trials) and the sweeper's MLflow parent run (the first writer of a sqlite store).
It imports nothing of navllm, so any package may use it.

`filelock.FileLock` takes a `flock` on POSIX: processes on one machine always exclude each
other, but on NFS the lock holds across machines only where the server supports locking
(NFSv4, or v3 with lockd); elsewhere use a database storage for studies shared by machines.

`announced_lock` is the same lock for work another process may be doing already (a stage):
it writes who holds it beside the lock file, so a process that has to wait says on what and
for whom before it blocks, and how long it waited once it holds the lock.
"""
from __future__ import annotations

import contextlib
import os
import socket
import time
from pathlib import Path
from typing import Callable, Iterator

from filelock import FileLock, Timeout


def file_lock(path: str | Path) -> FileLock:
    """A lock on `path` (created, with its directory, if missing): `with file_lock(p): ...`."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    return FileLock(path)


@contextlib.contextmanager
def announced_lock(path: str | Path, holder: str, say: Callable[[str], None]) -> Iterator[None]:
    """`file_lock(path)`, but a process that finds it taken calls `say` with what it waits on and
    who holds it (`<path>.holder`: host, pid, `holder`, since when) before blocking, and again
    once it got the lock. `holder` describes this process to the others (e.g. its variant)."""
    path = Path(path)
    lock, holder_file = file_lock(path), path.with_name(path.name + ".holder")
    try:
        lock.acquire(timeout=0)
    except Timeout:
        try:
            who = holder_file.read_text().strip() or "another process"
        except OSError:  # released between the two reads, or not yet written
            who = "another process"
        say(f"waiting for {path.name} ({path.parent}): held by {who}")
        started = time.time()
        lock.acquire()
        say(f"got {path.name} after waiting {time.time() - started:.1f} s")
    try:
        holder_file.write_text(f"{socket.gethostname()} pid {os.getpid()} ({holder}) since "
                               f"{time.strftime('%H:%M:%S')}\n")
        yield
    finally:
        holder_file.unlink(missing_ok=True)
        lock.release()
