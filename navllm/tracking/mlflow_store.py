"""MLflow wiring: one experiment per profile, one run per computed stage.

Every stage run carries what is needed to trace a number back to its inputs: the resolved
config (artifact `config.yaml`), the stage's own config as params, the code version, the
seed, and the run ids of its upstream stages as tags. A stage stopped by the sweep's pruner
(`navllm.sweep.TrialPruned`) ends KILLED with tag `navllm.pruned`; navllm.sweep never imports
navllm.tracking, so the two packages form no import cycle.
"""
from __future__ import annotations

import contextlib
import functools
import logging
import os
import platform
import re
import shutil
import sqlite3
import subprocess
import tempfile
import time
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import mlflow
from mlflow.entities import Param
from mlflow.store.tracking import DEFAULT_LOCAL_FILE_AND_ARTIFACT_PATH
from mlflow.tracking import MlflowClient
from mlflow.utils.uri import resolve_uri_if_local
from omegaconf import OmegaConf

from navllm.config_values import flatten
from navllm.sweep import TrialPruned
from navllm.sweep.study import sqlite_path
from navllm.tracking.types import RunContext, StageOutput

log = logging.getLogger(__name__)

REPO_DIR = Path(__file__).resolve().parents[2]
MAX_PARAM_CHARS = 6000  # MLflow's limit on a param value


@functools.lru_cache(maxsize=1)
def code_version() -> dict[str, str]:
    """Git commit of the navllm checkout, and whether it had uncommitted changes."""

    def git(*args: str) -> str:
        try:
            out = subprocess.run(
                ["git", "-C", str(REPO_DIR), *args], capture_output=True, text=True, timeout=10
            )
            return out.stdout.strip() if out.returncode == 0 else ""
        except (OSError, subprocess.TimeoutExpired):
            return ""

    commit = git("rev-parse", "HEAD") or "unknown"
    dirty = bool(git("status", "--porcelain", "--untracked-files=no"))
    return {"navllm.git_commit": commit, "navllm.git_dirty": str(dirty).lower()}


@functools.lru_cache(maxsize=1)
def machine() -> dict[str, str]:
    """The CPU and the kernels a stage ran on. Trained stages are bit-identical from run to run
    on one kind of machine, not across kinds: oneDNN picks its convolution kernels by the CPU's
    instruction set (AVX2, AVX-512, ...), and their last bits differ, so the weights drift
    apart over training (README, "GPUs and clusters"). These tags say which runs can be compared bit
    for bit."""
    import torch

    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    tags = {"navllm.machine.cpu": cpu, "navllm.machine.isa": torch.backends.cpu.get_cpu_capability(),
            "navllm.machine.torch": torch.__version__}
    if os.environ.get("ONEDNN_MAX_CPU_ISA"):  # a cap on oneDNN's kernels changes its results too
        tags["navllm.machine.onednn_max_isa"] = os.environ["ONEDNN_MAX_CPU_ISA"]
    return tags


def get_or_create_experiment(client: MlflowClient, name: str) -> str:
    """The id of the MLflow experiment `name`, created if it does not exist yet."""
    found = client.get_experiment_by_name(name)
    if found is not None:
        return found.experiment_id
    try:
        return client.create_experiment(name)
    except mlflow.exceptions.MlflowException:  # another process created it meanwhile
        return client.get_experiment_by_name(name).experiment_id


def empty_store_template() -> Path:
    """An empty sqlite store made by this MLflow version, kept under ~/.cache/navllm
    ($XDG_CACHE_HOME): built once per machine and version, then copied by `prepare_store`."""
    cache = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "navllm"
    template = cache / f"mlflow-{mlflow.__version__}-empty.db"
    if not template.is_file():
        cache.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryDirectory(dir=cache) as tmp:
            MlflowClient(tracking_uri=f"sqlite:///{tmp}/mlflow.db").search_experiments()
            os.replace(Path(tmp, "mlflow.db"), template)  # atomic: a racing process writes the same
    return template


def prepare_store(tracking_uri: str) -> None:
    """Start a new local sqlite store as a copy of an empty one (`empty_store_template`).

    MLflow creates its schema by running every migration, ~5 s of CPU for each new store (each
    test, bench and sweep in a fresh directory makes one); a copy takes milliseconds. The copy
    is MLflow's own empty store with its "Default" experiment pointed at ./mlruns of this
    directory, as MLflow would have made it. It lands atomically, so first writers cannot race
    on the schema. On any failure MLflow creates the store itself."""
    path = sqlite_path(tracking_uri)
    if path is None or path == ":memory:" or Path(path).exists():
        return
    target, template = Path(path), None
    try:
        template = empty_store_template()
        target.parent.mkdir(parents=True, exist_ok=True)
        tmp = target.with_name(f".{target.name}.{os.getpid()}.{time.monotonic_ns()}")
        try:
            shutil.copyfile(template, tmp)
            artifacts = Path(resolve_uri_if_local(DEFAULT_LOCAL_FILE_AND_ARTIFACT_PATH), "0")
            now = int(time.time() * 1000)
            with contextlib.closing(sqlite3.connect(tmp)) as db, db:
                db.execute("UPDATE experiments SET artifact_location = ?, creation_time = ?, "
                           "last_update_time = ? WHERE experiment_id = 0", (str(artifacts), now, now))
            try:
                os.link(tmp, target)  # fails if another process made the store meanwhile
            except FileExistsError:
                pass
        finally:
            Path(tmp).unlink(missing_ok=True)
    except sqlite3.Error as exc:  # a damaged template: made anew next time
        log.warning("the empty-store template %s is unreadable (%s): removed; MLflow creates %s",
                    template, exc, path)
        if template is not None:
            template.unlink(missing_ok=True)
    except (OSError, mlflow.exceptions.MlflowException) as exc:
        log.debug("no template copy for %s (%s): MLflow creates the store", path, exc)


def setup(tracking_uri: str, experiment: str) -> str:
    """Point MLflow at the store and make `experiment` the active one; returns its id."""
    prepare_store(tracking_uri)
    mlflow.set_tracking_uri(tracking_uri)
    experiment_id = get_or_create_experiment(MlflowClient(), experiment)
    mlflow.set_experiment(experiment_id=experiment_id)
    return experiment_id


def stage_tags(ctx: RunContext, name: str, key: str, upstream: dict[str, StageOutput]) -> dict:
    cfg = ctx.cfg
    tags = {
        "navllm.stage": name,
        "navllm.variant": ctx.variant,
        "navllm.profile": ctx.profile,
        "navllm.cache_key": key,
        "navllm.seed": str(cfg.seed),
        **code_version(),
        **machine(),
    }
    for up_name, up in upstream.items():
        tags[f"navllm.upstream.{up_name}"] = up.run_id
        if up.reused:
            tags[f"navllm.reused.{up_name}"] = "true"
    parent = cfg.tracking.get("parent_run_id")
    if parent:
        tags["mlflow.parentRunId"] = str(parent)
    return tags


# A trainer logs a few metrics per step (loss, accuracy, lr, ...); one store write per metric
# costs ~12 ms on sqlite here (~43 s of writes over small's IL training), so the metrics of one step are
# written together, in one call, when the next step begins and when the stage's run ends.
_step_metrics: dict = {"step": None, "values": {}}


def log_metric(name: str, value: float, step: int | None = None) -> None:
    """Log a metric of the active run; those of one step are written together (flush_metrics)."""
    pending = _step_metrics["values"]
    if step is None:
        mlflow.log_metric(name, float(value))
        return
    if pending and (step != _step_metrics["step"] or name in pending):
        flush_metrics()
    _step_metrics["step"] = step
    _step_metrics["values"][name] = float(value)


def flush_metrics() -> None:
    """Write the metrics log_metric holds back (those of the last step logged)."""
    values, step = _step_metrics["values"], _step_metrics["step"]
    _step_metrics["values"], _step_metrics["step"] = {}, None
    if values:
        mlflow.log_metrics(values, step=step)


@contextmanager
def start_stage_run(ctx: RunContext, name: str, tags: dict, previous_run_id: str | None):
    """Start (or, for an interrupted stage, resume) the stage's run."""
    flush_metrics()  # held-back metrics belong to the run that was active, not to this one
    setup(ctx.cfg.tracking.uri, ctx.cfg.tracking.experiment)
    run_name = f"{ctx.variant}/{name}"
    if previous_run_id is not None:
        try:
            MlflowClient().get_run(previous_run_id)
        except mlflow.exceptions.MlflowException:
            previous_run_id = None  # the store was reset: start a fresh run
    if previous_run_id is not None:
        run = mlflow.start_run(run_id=previous_run_id)
        mlflow.set_tag("navllm.resumed", "true")
    else:
        run = mlflow.start_run(run_name=run_name, tags=tags)
    try:
        yield run
        flush_metrics()
        mlflow.end_run("FINISHED")
    except BaseException as exc:
        try:
            flush_metrics()  # what the stage logged before it stopped
        except Exception:  # noqa: BLE001 - the stage's own error is the one to report
            _step_metrics["values"] = {}
        if isinstance(exc, TrialPruned):
            mlflow.set_tag("navllm.pruned", "true")
        stopped = isinstance(exc, (KeyboardInterrupt, TrialPruned))
        mlflow.end_run("KILLED" if stopped else "FAILED")
        raise


REUSED_TAG = "navllm.reused"  # a run that records a stage another run computed (it computed nothing)


def log_reused_stage(ctx: RunContext, out: StageOutput, stage_config: Any, tags: dict,
                     files: tuple[str, ...], metrics: dict) -> str:
    """A run of its own for a stage this job reused from the cache: a sweep trial's eval that
    another run computed (the w = 0.8 trial after `+variant=full eval.split=val`) would otherwise
    leave the trial without a run, and the report without its point. The run carries the stage's
    tags (the trial's parent among them) and config, `navllm.reused=true`, the computing run's id
    (`navllm.reused_run`), its final `metrics` and copies of `files`; timing skips it
    (navllm.report.timing)."""
    with start_stage_run(ctx, out.name, {**tags, REUSED_TAG: "true", "navllm.reused_run": out.run_id},
                         None) as run:
        log_stage_config(ctx, stage_config)
        mlflow.log_metrics({k: float(v) for k, v in metrics.items()})
        for name in files:
            mlflow.log_artifact(str(out.path(name)))
        return run.info.run_id


def log_stage_config(ctx: RunContext, stage_config: Any) -> None:
    """The full resolved config as an artifact; the stage's own config as params."""
    from navllm.config_values import to_plain

    run = mlflow.active_run()
    client = MlflowClient()
    existing = set(client.get_run(run.info.run_id).data.params)
    flat = {k or "value": str(v)[:MAX_PARAM_CHARS] for k, v in flatten(to_plain(stage_config)).items()}
    params = [Param(k, v) for k, v in flat.items() if k not in existing]
    for i in range(0, len(params), 100):  # MLflow takes at most 100 params per batch
        client.log_batch(run.info.run_id, params=params[i : i + 100])
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "config.yaml"
        path.write_text(OmegaConf.to_yaml(ctx.cfg, resolve=True))
        mlflow.log_artifact(str(path))


TOOL_TAG = "navllm.tool"  # a diagnostic's run (navllm.teacher_forced, navllm.probe): no stage


def log_tool_run(cfg: Any, tool: str, result: dict, upstream: dict[str, str]) -> str:
    """A diagnostic tool's result as one run of the profile's experiment, traceable like a
    stage's: the resolved config (`config.yaml`), the code version, the seed, the machine and
    the runs of the stages it read (`upstream`: stage -> run id, as tags
    `navllm.upstream.<stage>`), every number of `result` as a metric
    (nested keys joined by `/`, `observation+history` as `observation_history`) and the whole
    of it as `result.json`."""
    import json

    ctx = RunContext.from_config(cfg)
    tags = {TOOL_TAG: tool, "navllm.variant": ctx.variant, "navllm.profile": ctx.profile,
            "navllm.seed": str(cfg.seed), **code_version(), **machine(),
            **{f"navllm.upstream.{name}": run_id for name, run_id in upstream.items()}}

    flush_metrics()
    setup(cfg.tracking.uri, cfg.tracking.experiment)
    with mlflow.start_run(run_name=f"{ctx.variant}/{tool}", tags=tags) as run:
        mlflow.log_metrics({re.sub(r"[^\w\-. :/]", "_", name): float(value)  # MLflow's name characters
                            for name, value in flatten(result, sep="/").items()
                            if isinstance(value, (int, float)) and not isinstance(value, bool)})
        with tempfile.TemporaryDirectory() as tmp:
            (Path(tmp) / "config.yaml").write_text(OmegaConf.to_yaml(cfg, resolve=True))
            (Path(tmp) / "result.json").write_text(json.dumps(result, indent=1))
            mlflow.log_artifacts(tmp)
        return run.info.run_id
