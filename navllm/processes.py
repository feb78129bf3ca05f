"""How navllm starts worker processes: from multiprocessing's `spawn` context. (An ablation's
jobs are plain `python -m navllm.run` subprocesses: navllm.ablate.run_job.)

Workers are spawned, never forked: no pybullet or torch state is inherited from the parent.

A spawned child first re-imports the parent's `__main__` ("safe importing of the main module"):
under `python -m navllm.run` that is navllm.run with torch, Hydra and the pipeline, ~2.5 s in
each child before it starts its work, while navllm's workers (env workers, demo replay and
generation) only run functions of navllm.sim and navllm.demos. `main_not_reimported` hides
`__main__`'s spec and file while such workers start, so that multiprocessing sends neither and
the child skips that import; it leaves them visible when a callable handed to the workers lives
in `__main__` (a user's script), which the child must then import to find it.

A job run inside a joblib (loky) worker -- a sweep trial under `hydra/launcher=local_parallel`
-- has loky's start method as its process-wide default. multiprocessing hands that default's
name to every spawned child, which cannot resolve "loky" and dies before running a line
("cannot find context for 'loky'"; the eval then reports an environment worker that "died
without a word"). `spawn_context` resets the default to spawn first.
"""
from __future__ import annotations

import contextlib
import multiprocessing as mp
import sys

STANDARD_START_METHODS = ("spawn", "fork", "forkserver")


def spawn_context():
    """multiprocessing's spawn context, usable from any process (see the module docstring)."""
    current = mp.get_start_method(allow_none=True)
    if current is not None and current not in STANDARD_START_METHODS:
        mp.set_start_method("spawn", force=True)
    return mp.get_context("spawn")


def _defined_in_main(obj) -> bool:
    obj = getattr(obj, "func", obj)  # functools.partial: its function
    return getattr(obj, "__module__", None) == "__main__"


@contextlib.contextmanager
def main_not_reimported(*callables):
    """Workers started inside this block do not re-import `__main__` (see the module docstring),
    unless one of `callables` (what the workers will call) is defined there."""
    main = sys.modules.get("__main__")
    if main is None or any(_defined_in_main(c) for c in callables if c is not None):
        yield
        return
    saved = {k: main.__dict__[k] for k in ("__spec__", "__file__") if k in main.__dict__}
    main.__spec__ = None
    main.__dict__.pop("__file__", None)
    try:
        yield
    finally:
        main.__dict__.pop("__spec__", None)
        main.__dict__.update(saved)
