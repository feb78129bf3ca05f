"""Content-addressed stages, each tracked as one MLflow run.

A stage is a pure function of its config subset and its upstream stages' outputs, so its
cache key is a hash of exactly those. `run_stage` either reuses the finished entry
`<cache_dir>/<name>/<key>/` or computes it in `<key>.partial/` (kept across interruptions
so a trainer can resume from the checkpoints it left there) and renames it into place when
the computation returns: a rename is atomic, so a killed stage never leaves a half-written
entry. A file lock serialises processes that need the same stage at once (parallel sweep
trials share the world, demonstrations and the IL checkpoint).

Under `reuse_only()` a stage that is not finished raises `NotCached` instead of computing:
`navllm.ablate` runs a job in its own process only when some stage of it has work to do.
Under `keys_only()` a stage is its key alone (the config decides it, not the files): the report
learns so which eval run the composed config would make (`navllm.pipeline.stage_keys`).
"""
from __future__ import annotations

import contextlib
import contextvars
import hashlib
import json
import logging
import shutil
import time
from pathlib import Path
from typing import Any, Callable, Iterator

import mlflow

from navllm.config_values import to_plain
from navllm.locks import announced_lock
from navllm.tracking import mlflow_store
from navllm.tracking.types import RunContext, StageOutput

log = logging.getLogger(__name__)

STAGE_RECORD = "stage.json"  # written last into a finished entry: key, run id, config, timing
RUN_ID_FILE = "mlflow_run_id"  # written first into a partial entry so a resumed stage reuses its run


class NotCached(Exception):
    """Raised by `run_stage` under `reuse_only()` for a stage that has no finished entry."""

    def __init__(self, name: str, key: str):
        super().__init__(f"stage {name} (key {key}) has no finished entry")
        self.name, self.key = name, key


_REUSE_ONLY = contextvars.ContextVar("navllm_reuse_only", default=False)
_KEYS_ONLY: contextvars.ContextVar[dict | None] = contextvars.ContextVar("navllm_keys_only", default=None)


@contextlib.contextmanager
def reuse_only() -> Iterator[None]:
    """Within it, `run_stage` reuses finished entries and raises `NotCached` where it would
    compute (or resume, or wait on another process computing): nothing is written."""
    token = _REUSE_ONLY.set(True)
    try:
        yield
    finally:
        _REUSE_ONLY.reset(token)


@contextlib.contextmanager
def keys_only() -> Iterator[dict[str, str]]:
    """Within it, `run_stage` records each stage's key in the dict this yields ({name: key})
    and returns an output with no files (`keys_only=True`): nothing is read, computed, logged
    or written. A key is a function of the config and the upstream keys alone."""
    keys: dict[str, str] = {}
    token = _KEYS_ONLY.set(keys)
    try:
        yield keys
    finally:
        _KEYS_ONLY.reset(token)


def stage_key(name: str, version: int, config: Any, upstream: dict[str, StageOutput]) -> str:
    payload = {
        "name": name,
        "version": version,
        "config": to_plain(config),
        "upstream": {k: v.key for k, v in sorted(upstream.items())},
    }
    canonical = json.dumps(payload, sort_keys=True, separators=(",", ":"), default=str)
    return hashlib.sha256(canonical.encode()).hexdigest()[:16]


def file_digests(directory: Path) -> dict[str, dict]:
    """{relative path: {"size", "blake2b"}} of every file under `directory` but the record."""
    digests = {}
    for path in sorted(p for p in directory.rglob("*") if p.is_file()):
        rel = path.relative_to(directory).as_posix()
        if rel in (STAGE_RECORD, RUN_ID_FILE):
            continue
        h = hashlib.blake2b(digest_size=16)
        with open(path, "rb") as fh:
            for chunk in iter(lambda: fh.read(1 << 20), b""):
                h.update(chunk)
        digests[rel] = {"size": path.stat().st_size, "blake2b": h.hexdigest()}
    return digests


def entry_damage(final_dir: Path, record: dict) -> str | None:
    """What no longer matches the record's file list (None: the entry is intact). Sizes first,
    so a truncated file is found without reading the rest."""
    expected = record.get("files")
    if expected is None:
        return None  # an entry written before records listed files: nothing to check against
    for rel, want in expected.items():
        path = final_dir / rel
        if not path.is_file():
            return f"{path} is missing"
        if path.stat().st_size != want["size"]:
            return f"{path} has {path.stat().st_size} bytes, {want['size']} when written"
    actual = file_digests(final_dir)
    for rel, want in expected.items():
        if actual[rel]["blake2b"] != want["blake2b"]:
            return f"{final_dir / rel} changed since it was written (its digest differs)"
    return None


def _load_finished(final_dir: Path, name: str, key: str, move_damaged: bool = True) -> StageOutput | None:
    """The finished entry, or None if there is none or it was damaged (then moved aside, unless
    `move_damaged` is false: the process that computes it again does that)."""
    record_path = final_dir / STAGE_RECORD
    if not record_path.exists():
        return None
    record = json.loads(record_path.read_text())
    damage = entry_damage(final_dir, record)
    if damage is not None and not move_damaged:
        return None
    if damage is not None:
        stamp, n = time.strftime("%Y%m%d-%H%M%S"), 0
        while (aside := final_dir.with_name(f"{key}.corrupt-{stamp}" + (f"-{n}" if n else ""))).exists():
            n += 1
        final_dir.rename(aside)
        log.warning("stage %s: cache entry %s is damaged (%s); moved it to %s and computing the "
                    "stage again", name, key, damage, aside)
        return None
    return StageOutput(name, key, final_dir, record["run_id"], reused=True, record=record)


def finished_stage(ctx: RunContext, name: str, config: Any, upstream: dict[str, StageOutput],
                   version: int = 1) -> StageOutput | None:
    """The finished entry of stage `name` at this config and upstream, or None; it takes no
    lock and writes nothing (a finished entry is renamed into place whole)."""
    key = stage_key(name, version, config, upstream)
    return _load_finished(ctx.cache_dir / name / key, name, key, move_damaged=False)


def run_stage(
    ctx: RunContext,
    name: str,
    config: Any,
    upstream: dict[str, StageOutput],
    compute: Callable[[Path], dict | None],
    version: int = 1,
    tags: dict[str, str] | None = None,
) -> StageOutput:
    """Reuse or compute stage `name`.

    `compute(workdir)` runs with this stage's MLflow run active (log with `mlflow.*`),
    writes its outputs into `workdir`, and may return a dict of final metrics.
    """
    key = stage_key(name, version, config, upstream)
    final_dir = ctx.cache_dir / name / key
    partial_dir = ctx.cache_dir / name / f"{key}.partial"

    keys = _KEYS_ONLY.get()
    if keys is not None:
        keys[name] = key
        return StageOutput(name, key, final_dir, "", reused=False, keys_only=True)

    if _REUSE_ONLY.get():  # no lock: a finished entry is renamed into place whole
        finished = _load_finished(final_dir, name, key, move_damaged=False)
        if finished is None:
            raise NotCached(name, key)
        log.info("stage %-12s reused  (key %s, run %s)", name, key, finished.run_id)
        return finished

    # a job that needs a stage another job is computing waits here, and says so in its log
    waiting = lambda message: log.info("stage %-12s %s", name, message)  # noqa: E731
    with announced_lock(ctx.cache_dir / name / f"{key}.lock", f"variant {ctx.variant}", waiting):
        finished = _load_finished(final_dir, name, key)
        if finished is not None:
            log.info("stage %-12s reused  (key %s, run %s)", name, key, finished.run_id)
            return finished

        resuming = partial_dir.exists()
        partial_dir.mkdir(parents=True, exist_ok=True)
        run_id_path = partial_dir / RUN_ID_FILE
        previous_run_id = run_id_path.read_text().strip() if run_id_path.exists() else None
        log.info(
            "stage %-12s %s (key %s)", name, "resuming" if resuming else "computing", key
        )

        started = time.time()
        run_tags = mlflow_store.stage_tags(ctx, name, key, upstream)
        run_tags.update(tags or {})
        with mlflow_store.start_stage_run(ctx, name, run_tags, previous_run_id) as run:
            run_id = run.info.run_id
            run_id_path.write_text(run_id)
            mlflow_store.log_stage_config(ctx, config)
            metrics = compute(partial_dir) or {}
            wall_time = time.time() - started
            metrics = {**metrics, "wall_time_s": wall_time}
            mlflow.log_metrics({k: float(v) for k, v in metrics.items()})

        record = {
            "name": name,
            "key": key,
            "version": version,
            "run_id": run_id,
            "config": to_plain(config),
            "upstream": {k: {"key": v.key, "run_id": v.run_id} for k, v in upstream.items()},
            "wall_time_s": wall_time,
            "finished_at": time.strftime("%Y-%m-%dT%H:%M:%S"),
            "files": file_digests(partial_dir),
        }
        (partial_dir / STAGE_RECORD).write_text(json.dumps(record, indent=2, default=str))
        run_id_path.unlink()
        if final_dir.exists():  # a stale directory without a record: replace it
            shutil.rmtree(final_dir)
        partial_dir.rename(final_dir)
        log.info("stage %-12s done in %.1f s (run %s)", name, wall_time, run_id)
        return StageOutput(name, key, final_dir, run_id, reused=False, record=record)
