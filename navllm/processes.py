"""How navllm starts processes: workers from multiprocessing's `spawn` context, an ablation's
jobs from a job server (`run_module_as_job`).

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

An ablation's jobs (`python -m navllm.run ...`, navllm.ablate) each spent ~4 s importing torch,
transformers, mlflow, Hydra and the pipeline before their first stage. `run_module_as_job` forks
them from multiprocessing's forkserver, a server process that imported JOB_PRELOAD once and
has run nothing since (no torch op, no pybullet client, no tracking store open): a cached job's
whole run takes ~1.1 s instead of ~4.8 s as a subprocess. The job gets the ablation's working
directory and environment as they are when it starts, and runs the module as `python -m` would
(`runpy`, as `__main__`), its output in its log file.
"""
from __future__ import annotations

import atexit
import contextlib
import multiprocessing as mp
import os
import runpy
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


# What the job server imports once for every job (the heavy part of a navllm.run start-up).
JOB_PRELOAD = ("navllm.pipeline", "navllm.sweep.study", "transformers.models.llama.modeling_llama", "hydra")


def _job_main(command: list[str], log_path: str, cwd: str, env: dict) -> None:
    """In the forked job: the caller's directory and environment, output to the log, then the
    module as `python -m MODULE ARGS` runs it (a SystemExit's code is the job's exit code), and
    the exit handlers it registered (MLflow's, logging's) as at an interpreter's exit."""
    mp.set_start_method(None, force=True)  # multiprocessing forced forkserver here; a job has the default
    os.chdir(cwd)
    os.environ.clear()
    os.environ.update(env)
    fd = os.open(log_path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
    os.dup2(fd, 1)
    os.dup2(fd, 2)
    os.close(fd)
    sys.stdout = open(1, "w", buffering=1, closefd=False)  # noqa: SIM115 - the job's stdout until it exits
    sys.stderr = open(2, "w", buffering=1, closefd=False)  # noqa: SIM115
    module, args = command[2], command[3:]
    sys.argv = [module, *args]  # runpy sets argv[0] to the module's file
    try:
        runpy.run_module(module, run_name="__main__", alter_sys=True)
    finally:
        atexit._run_exitfuncs()  # multiprocessing ends its children with os._exit, which skips them


def start_job_server():
    """The forkserver context, its server started now (it imports JOB_PRELOAD, ~5 s, while the
    caller goes on); None where the platform has no forkserver. Later calls reuse the server."""
    if "forkserver" not in mp.get_all_start_methods():
        return None
    from multiprocessing import forkserver

    ctx = mp.get_context("forkserver")
    ctx.set_forkserver_preload(list(JOB_PRELOAD))  # read once, when the server starts
    forkserver.ensure_running()
    return ctx


def run_module_as_job(command: list[str], log_path, cwd=None) -> int:
    """Run `command` ([python, "-m", module, *args]) to its end with its output appended to
    `log_path`; returns its exit code (negative: killed by that signal), as subprocess.run would.
    Forked from the job server (see the module docstring); a plain subprocess where the
    platform has no forkserver."""
    if len(command) < 3 or command[1] != "-m":
        raise ValueError(f"run_module_as_job runs `python -m MODULE ...` commands, got {command[:3]}")
    ctx = start_job_server()
    if ctx is None:
        import subprocess

        with open(log_path, "a") as out:
            return subprocess.run(command, stdout=out, stderr=subprocess.STDOUT, cwd=cwd).returncode
    job = ctx.Process(target=_job_main, args=(list(command), str(log_path), str(cwd or os.getcwd()),
                                              dict(os.environ)), name=f"job {command[2]}", daemon=False)
    job.start()
    job.join()
    return job.exitcode
