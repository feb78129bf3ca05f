"""The one way navllm starts worker processes: multiprocessing's `spawn` context.

Workers are spawned, never forked: no pybullet or torch state is inherited from the parent.

A job run inside a joblib (loky) worker -- a sweep trial under `hydra/launcher=local_parallel`
-- has loky's start method as its process-wide default. multiprocessing hands that default's
name to every spawned child, which cannot resolve "loky" and dies before running a line
("cannot find context for 'loky'"; the eval then reports an environment worker that "died
without a word"). `spawn_context` resets the default to spawn first.
"""
from __future__ import annotations

import multiprocessing as mp

STANDARD_START_METHODS = ("spawn", "fork", "forkserver")


def spawn_context():
    """multiprocessing's spawn context, usable from any process (see the module docstring)."""
    current = mp.get_start_method(allow_none=True)
    if current is not None and current not in STANDARD_START_METHODS:
        mp.set_start_method("spawn", force=True)
    return mp.get_context("spawn")
