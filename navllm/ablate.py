"""`python -m navllm.ablate [profile=small] [ablate.jobs=2] [overrides]`: the paper's whole ablation.

Runs every job in `ablate.jobs_order`, each as its own `python -m navllm.run` process: a variant
or baseline from conf/variant, optionally with overrides (`il eval.mode=argmax`), `sweep:NAME` for
a sweep in sweeps/ (its trials evaluate on val), or `best:NAME`, which waits for that sweep and
evaluates its best point on test. Every job but a sweep runs once per training seed in
`ablate.seeds` (`seed=S`); the sweep tunes at the first seed. Jobs run `ablate.jobs` of them at
once, then the report is built. Jobs share upstream stages (homes, demonstrations, the IL
collector, the LLM, the observation encoder) through the stage cache, whose per-stage lock makes
a job that needs a stage another job is computing wait for it and reuse it: nothing is computed
twice. Every stage is cached, so re-running after it finished recomputes nothing, and a job
whose stages are all cached is not even launched: before the first job starts, each job's
pipeline runs here under `stage_cache.reuse_only()` (~0.1 s a job), and a sweep whose study
already holds its trials is not relaunched (`ablate.reuse_check: false` launches every job). A
job that fails is reported with the tail of its log and the rest go on (its report cell says
"not run" with the command that fills it).

Rounds (`ablate.round_homes`, `plan_rounds`): round k evaluates every row (every job but a
sweep or a best point) on the first `round_homes[k]` test homes (`eval.episodes=N`), then the
report is rebuilt on those episodes, its first line "interim: N of M test episodes, H of S
homes"; the last round evaluates every episode and gives the final report. A row's rounds reuse
each other's episodes (navllm.stages.evaluated_prefix), so the final numbers are those of one
unsplit evaluation, and an interrupted ablation resumes at the next round. The rows' training
comes with their first round, before any second one; the sweep's trials are spread over the
rounds but the last. A sweep's parts run one after the other, except where its sampler gives
trial n the same point whatever ran before (a seeded grid or random sampler, `parallel_sweeps`):
then each trial is a launch of its own that waits for no other, so the sweep (the longest
chain: a fine-tune and a val evaluation a trial) is not played one trial at a time while the
rows run out, with a worker idle at the end. Of a round's ready rows the longest (at its own
rate so far) starts first, so that the short ones fill in at the round's end.

Each launch's output is appended to `<ablate.log_dir>/<job>[_round_k].log` (a resumed job's
earlier attempts stay above, each from its "$ <command>" line); the console shows a line
per launch and a bar that counts evaluated episodes over every launch (a running job's own
progress read from its log), with an ETA from each chain's rate so far (Progress), the round and
the jobs running.
Ctrl-C stops the ablation (exit 130): no job starts after it, the running ones stop on the same
signal (they share its process group), and the same command resumes, every finished stage reused.
The wall time over the pieces, the gaps between them left out, is kept in
`<ablate.log_dir>/wall_clock.json` (WallClock) and given after each round and at the end.
With `jobs` > 1 each job gets `threads // jobs` torch threads (at least 1; the default `threads`
is 1 already), so the jobs share the cores instead of fighting over them.

Where the jobs run: by default each is a local subprocess (`run_job`). `hydra/launcher=slurm`
(conf/hydra/launcher/slurm.yaml, as for sweeps) or `hydra/launcher=submitit_local` submits each
job through submitit instead: the submitted function is `run_job` itself, so a SLURM job (or a
submitit local job) runs the very same `navllm.run` command and writes the same log.
`ablate.jobs` still caps how many are queued at once (on a cluster: as many as you like). The
jobs then share the stage cache on a shared filesystem and one tracking store
(tracking.uri=http://... or postgresql+psycopg2://...), see the README.
"""
from __future__ import annotations

import contextlib
import functools
import json
import logging
import math
import re
import shlex
import subprocess
import sys
import threading
import time
from concurrent.futures import FIRST_COMPLETED, Future, ThreadPoolExecutor, wait
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

from hydra.errors import HydraException
from omegaconf import DictConfig, OmegaConf
from omegaconf.errors import OmegaConfBaseException
from tqdm import tqdm

from navllm.config import load_config, load_hydra_config
from navllm.validate import ConfigError, bad_value, check_config, exit_on_config_error

log = logging.getLogger("navllm.ablate")
SWEEP_PREFIX = "sweep:"
BEST_PREFIX = "best:"


def expand_jobs(cfg: DictConfig) -> list[str]:
    """`ablate.jobs_order` with every job but a sweep repeated per training seed (`ablate.seeds`):
    `il` with seeds [0, 1] gives `il seed=0`, `il seed=1` (one seed, the config's: `il`). The sweep tunes at the first seed only
    (its trials are on val and choose one weight for all seeds)."""
    seeds = [int(s) for s in cfg.ablate.seeds]
    if seeds == [int(cfg.seed)]:  # one seed, the config's own: the jobs as written
        return [str(j) for j in cfg.ablate.jobs_order]
    jobs = []
    for job in (str(j) for j in cfg.ablate.jobs_order):
        if job.startswith(SWEEP_PREFIX):
            jobs.append(f"{job} seed={seeds[0]}")
        else:
            jobs += [f"{job} seed={seed}" for seed in seeds]
    return jobs


def split_job(job: str) -> tuple[str, list[str]]:
    """`"il eval.mode=argmax seed=0"` -> ("il", ["eval.mode=argmax", "seed=0"])."""
    name, *job_overrides = job.split()
    return name, job_overrides


def job_command(cfg: DictConfig, job: str, overrides: list[str], threads: int | None,
                best: list[str] | None = None, round_overrides: tuple[str, ...] = ()) -> list[str]:
    """The `python -m navllm.run` command line of one ablation job (`best`: a `best:` job's
    overrides, read from its sweep's study once it finished; `round_overrides`: its round's,
    `eval.episodes=N` or a sweep part's `hydra.sweeper.n_trials=T`)."""
    name, job_overrides = split_job(job)
    extra = [f"threads={threads}"] if threads is not None else []
    if name.startswith(SWEEP_PREFIX):
        trials = round_overrides or (f"hydra.sweeper.n_trials={int(cfg.ablate.sweep_trials)}",)
        return [sys.executable, "-m", "navllm.run", "-m", f"+sweep={name[len(SWEEP_PREFIX):]}", *overrides,
                *job_overrides, *extra, *trials]
    if name.startswith(BEST_PREFIX):  # the sweep's variant at its best point, on test
        variant = str(sweep_variant(name[len(BEST_PREFIX):], overrides))
        return [sys.executable, "-m", "navllm.run", f"+variant={variant}", *overrides, *job_overrides,
                *(best or ["<the sweep's best point>"]), *extra]
    return [sys.executable, "-m", "navllm.run", f"+variant={name}", *overrides, *job_overrides, *round_overrides,
            *extra]


def sweep_config(sweep: str, overrides: list[str]) -> DictConfig:
    """A sweep's composed config, its `hydra.sweeper` node included."""
    from hydra import compose, initialize_config_dir

    from navllm.config import CONF_DIR, register_schemas

    register_schemas()
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        return compose(config_name="config", overrides=[f"+sweep={sweep}", *overrides], return_hydra_config=True)


ORDER_FREE_SAMPLERS = ("grid", "random")  # trial n's point depends on n (and the seed) alone


def parallel_sweeps(jobs_order: list[str], overrides: list[str]) -> frozenset[str]:
    """The sweeps of `jobs_order` whose parts may run at once: a seeded grid or random sampler
    gives trial n the same point whatever ran before it, so the study ends with the same trials
    (TPE's points depend on the results before: its parts run one after the other)."""
    found = set()
    for job in (j for j in jobs_order if job_kind(j) == "sweep"):
        name, job_overrides = split_job(job)
        sampler = sweep_config(name[len(SWEEP_PREFIX):], [*overrides, *job_overrides]).hydra.sweeper.sampler
        if str(sampler.name).lower() in ORDER_FREE_SAMPLERS and sampler.get("seed") is not None:
            found.add(name)
    return frozenset(found)


def sweep_variant(sweep: str, overrides: list[str]) -> str:
    return str(sweep_config(sweep, overrides).variant.name)


def best_point(sweep: str, overrides: list[str], launch_dir: Path) -> list[str]:
    """The best COMPLETE trial's parameters of a sweep's study, as overrides (`model.mix_weight=0.8`),
    by the report's rule (navllm.report.store.best_point): of tied trials the one at the
    variant's own values (the composed config's, e.g. full's mix_weight 0.8), else the lowest."""
    import optuna

    from navllm.report.store import best_point as best_of, same_value
    from navllm.sweep.study import mismatch_message, resolve_storage

    cfg = sweep_config(sweep, overrides)
    sweeper = cfg.hydra.sweeper
    storage = resolve_storage(sweeper.storage, str(sweeper.study_name), launch_dir)
    study = optuna.load_study(study_name=str(sweeper.study_name), storage=storage)
    mismatch = study_mismatch(study, cfg)
    if mismatch is not None:
        raise RuntimeError(f"sweep {sweep}: {mismatch_message(str(sweeper.study_name), storage, mismatch)}")
    done = [t for t in study.trials if t.state == optuna.trial.TrialState.COMPLETE]
    if not done:
        raise RuntimeError(f"sweep {sweep}: no COMPLETE trial in study {sweeper.study_name}; run the sweep first")
    sign = 1.0 if study.direction == optuna.study.StudyDirection.MAXIMIZE else -1.0
    best = best_of(done, lambda t: sign * t.value,
                   lambda t: all(same_value(v, OmegaConf.select(cfg, name)) for name, v in t.params.items()),
                   lambda t: [value for _, value in sorted(t.params.items())])
    return [f"{name}={value}" for name, value in sorted(best.params.items())]


def study_mismatch(study, cfg: DictConfig) -> str | None:
    """How the config `study`'s trials were made under differs from the sweep's composed `cfg`
    (None: the same, or not recorded); the sweeper's own check (navllm.sweep.study)."""
    from navllm.sweep.space import parse_space
    from navllm.sweep.study import config_mismatch, trial_config

    sweeper = cfg.hydra.sweeper
    searched = [d.name for d in parse_space(OmegaConf.to_container(sweeper.params, resolve=True))]
    return config_mismatch(study, trial_config(cfg, searched, list(sweeper.not_in_trial_config)))


def sweep_trials(sweep: str, overrides: list[str], launch_dir: Path) -> list | None:
    """The trials of the sweep's study, or None when there is no study of this config yet (a
    study made under another config: relaunched, its sweep stops with what to do about it)."""
    import optuna

    from navllm.sweep.study import resolve_storage

    cfg = sweep_config(sweep, overrides)
    sweeper = cfg.hydra.sweeper
    storage = resolve_storage(sweeper.storage, str(sweeper.study_name), launch_dir)
    try:
        study = optuna.load_study(study_name=str(sweeper.study_name), storage=storage)
    except KeyError:  # no study of that name yet
        return None
    if study_mismatch(study, cfg) is not None:
        return None
    return study.get_trials(deepcopy=False)


def sweep_is_complete(sweep: str, overrides: list[str], launch_dir: Path, n_trials: int) -> bool:
    """Whether relaunching the sweep would add no trial: its study holds n_trials counted trials
    of this config and none of them is still RUNNING (its sweeper may be alive elsewhere, or
    dead and due to be replaced by the next launch)."""
    import optuna

    from navllm.sweep.study import counted_trials

    trials = sweep_trials(sweep, overrides, launch_dir)
    if trials is None:
        return False
    running = any(t.state == optuna.trial.TrialState.RUNNING for t in trials)
    return not running and counted_trials(trials) >= n_trials


@contextlib.contextmanager
def navllm_logs_to(log_path: Path):
    """navllm's log records (the stages' "reused" lines) appended to `log_path`, not the console."""
    logger = logging.getLogger("navllm")
    handler = logging.FileHandler(log_path, mode="a")
    handler.setFormatter(logging.Formatter("[%(asctime)s][%(name)s][%(levelname)s] - %(message)s"))
    propagate, level = logger.propagate, logger.level
    logger.addHandler(handler)
    logger.propagate = False
    logger.setLevel(logging.INFO)
    try:
        yield
    finally:
        logger.removeHandler(handler)
        handler.close()
        logger.propagate, logger.level = propagate, level


def cached_metrics(command: list[str], log_path: Path) -> dict | None:
    """A `navllm.run` job's eval metrics when every one of its stages is finished in the cache,
    run in this process under `reuse_only()` (nothing is computed or written; its log says so);
    None when some stage has work to do, and the job needs a process of its own."""
    from navllm.run import run
    from navllm.tracking.stage_cache import NotCached, reuse_only

    with navllm_logs_to(log_path), reuse_only():
        logging.getLogger("navllm").info("$ %s  (every stage cached: checked by navllm.ablate in its process)",
                                         " ".join(command[1:]))
        try:
            return run(composed(tuple(command[3:])))  # [python, -m, navllm.run, *overrides]
        except NotCached as missing:
            logging.getLogger("navllm").info("%s: the job runs in its own process", missing)
        except Exception as error:  # noqa: BLE001 - the job's own process meets it again and reports it
            logging.getLogger("navllm").info("%s: the job runs in its own process", error)
    return None


def run_job(command: list[str], log_path: Path, cwd: Path | None = None) -> tuple[int, float]:
    """Run one job (`python -m navllm.run ...`) as a subprocess with its output in `log_path`;
    returns (exit code, minutes). Called here by the local runner, or inside a submitit job
    (then `cwd` is the launch directory): a job runs the one way everywhere."""
    started = time.time()
    with open(log_path, "a") as out:  # appended: an earlier attempt's log (a killed run, say) stays above
        out.write("$ " + " ".join(command[1:]) + "\n")
        out.flush()
        code = subprocess.run(command, stdout=out, stderr=subprocess.STDOUT, cwd=cwd).returncode
    return code, (time.time() - started) / 60


# --- submitit: the ablation's jobs on SLURM (hydra/launcher=slurm) or one machine (submitit_local)

SUBMITIT_LAUNCHERS = {"SlurmLauncher": "slurm", "LocalLauncher": "local"}  # hydra-submitit-launcher's
LAUNCHER_OVERRIDES = ("hydra/launcher=", "hydra.launcher.")  # the ablation's, not its jobs'


def submitit_cluster(launcher: DictConfig | None) -> str | None:
    """"slurm" or "local" when `hydra.launcher` is one of hydra-submitit-launcher's, else None
    (Hydra's basic or joblib launcher: the jobs run as local subprocesses)."""
    target = str((launcher or {}).get("_target_", ""))
    return SUBMITIT_LAUNCHERS.get(target.rsplit(".", 1)[-1])


def submitit_parameters(cluster: str, launcher: DictConfig) -> tuple[dict, dict]:
    """(AutoExecutor's init keywords, its update_parameters keywords) from `hydra.launcher`, mapped
    the way hydra-submitit-launcher maps them: the shared keys (timeout_min, cpus_per_task,
    gpus_per_node, mem_gb, ...) as they are, the others with the executor's prefix
    (partition -> slurm_partition)."""
    from hydra_plugins.hydra_submitit_launcher.config import BaseQueueConf

    params = OmegaConf.to_container(launcher, resolve=False)  # hydra.* interpolations resolve only in a job
    init = {f"{cluster}_max_num_timeout": params.pop("max_num_timeout")} if "max_num_timeout" in params else {}
    for key in ("_target_", "submitit_folder", "name"):  # the folder and the job names are the ablation's
        params.pop(key, None)
    shared = set(OmegaConf.structured(BaseQueueConf).keys())
    return init, {k if k in shared else f"{cluster}_{k}": v for k, v in params.items()}


def submitit_executor(cluster: str, launcher: DictConfig, folder: Path, name: str):
    import submitit

    init, params = submitit_parameters(cluster, launcher)
    try:
        executor = submitit.AutoExecutor(folder=str(folder), cluster=cluster, **init)
    except RuntimeError as error:  # e.g. no srun: not on a SLURM cluster
        raise ConfigError("hydra/launcher", f"hydra/launcher: submitit cannot submit {cluster} jobs here ({error}). "
                          f"Fix: run from a SLURM login node, or use hydra/launcher=submitit_local "
                          f"(one machine) or leave hydra/launcher out (local subprocesses)") from None
    executor.update_parameters(name=name, **params)
    return executor


def submitit_runner(cluster: str, launcher: DictConfig, folder: Path, say: Callable[[str], None]) -> Callable:
    """A drop-in for `run_job` that submits it as a submitit job and waits for its result."""
    def run_submitted(command: list[str], log_path: Path) -> tuple[int, float]:
        started, name = time.time(), f"navllm-{log_path.stem}"
        job = submitit_executor(cluster, launcher, folder, name).submit(run_job, command, log_path, Path.cwd())
        say(f"{log_path.stem}: submitted as {cluster} job {job.job_id} (submitit logs: {folder})")
        try:
            return job.result()
        except Exception as error:  # the job itself died (timeout, pre-emption, node failure)
            with open(log_path, "a") as out:
                out.write(f"\nsubmitit job {job.job_id} failed: {error}\n(see {job.paths.stderr})\n")
            return -1, (time.time() - started) / 60

    return run_submitted


def _tail(path: Path, lines: int = 15) -> str:
    text = path.read_text(errors="replace").replace("\r", "\n").splitlines()
    return "\n".join("    " + line for line in text[-lines:])


@functools.lru_cache(maxsize=None)
def composed(overrides: tuple[str, ...]) -> DictConfig:
    """`load_config(overrides)`, composed once per ablation (~1 s each): `check_jobs` and
    `cached_metrics` compose the same jobs."""
    return load_config(list(overrides))


def job_config(job: str, overrides: list[str]) -> DictConfig:
    """The composed config the job's `navllm.run` process will see (its sweep's base config for a
    sweep or best-point job)."""
    name, job_overrides = split_job(job)
    if name.startswith(SWEEP_PREFIX):
        choice = f"+sweep={name[len(SWEEP_PREFIX):]}"
    elif name.startswith(BEST_PREFIX):
        choice = f"+variant={sweep_variant(name[len(BEST_PREFIX):], overrides)}"
    else:
        choice = f"+variant={name}"
    return composed((choice, *overrides, *job_overrides))


def check_jobs(cfg: DictConfig, jobs_order: list[str], overrides: list[str]) -> None:
    """Every job's config passes navllm.validate before the first job starts: a bad override
    fails the ablation in seconds, not after the jobs before the one it breaks."""
    if int(cfg.ablate.jobs) < 1:
        raise bad_value("ablate.jobs", cfg.ablate.jobs, "run at least 1 job at a time", "set ablate.jobs=1 or more")
    seeds = list(cfg.ablate.seeds)
    if not seeds or any(not isinstance(s, int) or isinstance(s, bool) for s in seeds) or len(set(seeds)) < len(seeds):
        raise bad_value("ablate.seeds", seeds, "must be a non-empty list of distinct integers",
                        "set ablate.seeds=[0] or ablate.seeds=[0,1,2]")
    sweeps = {split_job(j)[0][len(SWEEP_PREFIX):] for j in jobs_order if j.startswith(SWEEP_PREFIX)}
    for job in jobs_order:
        name = split_job(job)[0]
        if name.startswith(BEST_PREFIX) and name[len(BEST_PREFIX):] not in sweeps:
            raise ConfigError("ablate.jobs_order", f"job {name} evaluates the best point of a sweep the ablation "
                              f"does not run. Fix: add sweep:{name[len(BEST_PREFIX):]} before it")
    for job in jobs_order:
        try:
            check_config(job_config(job, overrides))
        except ConfigError as error:
            raise ConfigError(error.key, f"job {job}: {error}") from None
        except (HydraException, OmegaConfBaseException) as error:  # it does not even compose
            first = str(error).strip().splitlines()[0]
            raise ConfigError("ablate.jobs_order", f"job {job}: {first}. Fix: name a variant in conf/variant/ "
                              f"or sweep:NAME for a sweep in sweeps/, and check the overrides") from None


# --- rounds: every row on the next test homes, then an interim report -----------------------


def job_kind(job: str) -> str:
    """"sweep" (`sweep:NAME`), "best" (`best:NAME`) or "row" (a variant, a baseline, an extra mode)."""
    name = split_job(job)[0]
    return "sweep" if name.startswith(SWEEP_PREFIX) else "best" if name.startswith(BEST_PREFIX) else "row"


@dataclass(frozen=True)
class Task:
    """One launch of a job of `ablate.jobs_order` in round `round`: `extra` holds the round's
    overrides (`eval.episodes=N` for a row's interim round, `hydra.sweeper.n_trials=T` for a
    sweep's part); `episodes` is the evaluation work it adds (its new test episodes, or its
    trials' val episodes); `label` names it on the console and its log file."""

    job: str
    round: int
    extra: tuple[str, ...]
    episodes: int
    label: str
    study_trials: int = 0  # a sweep's part: the trials its study holds once it and the parts before it are done

    @property
    def kind(self) -> str:
        return job_kind(self.job)

    @property
    def chain(self) -> str:
        """The launches of one chain run one after the other: a row's rounds; a sweep's parts and
        then its best point."""
        if self.kind == "row":
            return self.job
        name = split_job(self.job)[0]
        return SWEEP_PREFIX + name.split(":", 1)[1]


def round_episodes(cfg: DictConfig) -> list[int]:
    """The test episodes every row holds after each round: the episodes of the first
    `ablate.round_homes[k]` test homes, then all of `eval.episodes` (the last round)."""
    from navllm.sim.episodes import home_episode_counts

    per_home = home_episode_counts("test", cfg.sim)
    total = min(int(cfg.eval.episodes), sum(per_home))
    ends = sorted({min(sum(per_home[:int(h)]), total) for h in cfg.ablate.round_homes})
    return [n for n in ends if 0 < n < total] + [total]


def plan_rounds(jobs_order: list[str], rounds: list[int], sweep_trials: int, val_episodes: int,
                parallel_sweeps: frozenset[str] = frozenset()) -> list[Task]:
    """Every launch, in the order they start. Round k launches every row on the first
    `rounds[k]` test episodes (`eval.episodes=N`; the last round: all of them), each reusing its
    earlier rounds' records (navllm.stages.evaluated_prefix). A row's first launch trains it,
    so every row's training comes before any second round. With several rounds the sweep's
    trials are spread over the rounds but the last, a part after that round's rows (each part
    relaunches the sweep with a larger `n_trials`; the study keeps the earlier trials), so the
    sweep is done before the last round; its `best:` jobs, planned after its last part, evaluate
    its best point on every test episode, the first launch to start once the sweep is done. A
    sweep of `parallel_sweeps` (its points do not depend on earlier trials' results) has a
    launch per trial (the study's whole `n_trials`, `launch_trials=1`) that waits for no other
    launch, so that its trials run at once and the sweep, the longest chain, does not run one
    trial at a time into the last round. One round: the jobs in `jobs_order`'s own order."""
    last = len(rounds)
    parts = max(last - 1, 1)
    trials = sorted({math.ceil(sweep_trials * (p + 1) / parts) for p in range(parts)})

    def row(job: str, k: int) -> Task:
        extra = (f"eval.episodes={rounds[k - 1]}",) if k < last else ()
        label = f"{job} round {k}" if last > 1 else job
        return Task(job, k, extra, rounds[k - 1] - (rounds[k - 2] if k > 1 else 0), label)

    def sweep_part(job: str, p: int) -> list[Task]:
        done = trials[p - 2] if p > 1 else 0
        if split_job(job)[0] in parallel_sweeps and len(trials) > 1:  # a launch per trial, any of them at once
            extra = (f"hydra.sweeper.n_trials={trials[-1]}", "hydra.sweeper.launch_trials=1")
            return [Task(job, p, extra, val_episodes, f"{job} trial {n}", n) for n in range(done + 1, trials[p - 1] + 1)]
        label = f"{job} trials {done + 1}-{trials[p - 1]}" if len(trials) > 1 else job
        return [Task(job, p, (f"hydra.sweeper.n_trials={trials[p - 1]}",), (trials[p - 1] - done) * val_episodes,
                     label, trials[p - 1])]

    def best(job: str) -> Task:
        return Task(job, last, (), rounds[-1], job)

    if last == 1:
        make = {"row": lambda job: [row(job, 1)], "sweep": lambda job: sweep_part(job, 1), "best": lambda job: [best(job)]}
        return [task for job in jobs_order for task in make[job_kind(job)](job)]
    def in_round(job: str, k: int) -> bool:  # a row that sets its own eval.episodes is evaluated whole
        own = any(o.startswith("eval.episodes=") for o in split_job(job)[1])
        return job_kind(job) == "row" and (k == last or not own)

    tasks = []
    for k in range(1, last + 1):
        tasks += [row(job, k) for job in jobs_order if in_round(job, k)]
        if k <= len(trials):
            tasks += [task for job in jobs_order if job_kind(job) == "sweep" for task in sweep_part(job, k)]
        if k == len(trials):  # ahead of the later rounds' rows: it starts once the sweep is done
            tasks += [best(job) for job in jobs_order if job_kind(job) == "best"]
    return tasks


def check_rounds(cfg: DictConfig) -> list[int]:
    """`ablate.round_homes` as the test episodes after each round (`round_episodes`)."""
    homes = list(cfg.ablate.round_homes or [])
    if any(h < 1 for h in homes):  # the schema (navllm.config.AblateConfig) makes them ints
        raise bad_value("ablate.round_homes", homes, "each interim round ends after a number (>= 1) of test homes",
                        "set ablate.round_homes=[] (one round) or e.g. ablate.round_homes=[2,6,12]")
    return round_episodes(cfg)


def interim_report(cfg: DictConfig, episodes: int, overrides: list[str]):
    """The report on the first `episodes` test episodes: every row's runs of its interim round
    (`overrides`: the ablation's, which its jobs ran with)."""
    from navllm.report import build_report

    return build_report(OmegaConf.merge(cfg, {"report": {"identity": {"episodes": episodes}}}), interim=True,
                        overrides=overrides)


def last_attempt(text: str) -> str:
    """A job's log from its last attempt on: each launch appends from a line "$ <command>", each
    reuse check from its logged "... - $ <command>  (every stage cached: ...)" line."""
    return log_attempts(text)[-1]


def log_attempts(text: str) -> list[str]:
    """A job's log cut at the start of each attempt (see `last_attempt`), oldest first."""
    lines = text.splitlines(keepends=True)
    starts = [i for i, line in enumerate(lines) if line.startswith("$ ") or "] - $ " in line]
    if not starts:
        return [text]
    return ["".join(lines[a:b]) for a, b in zip(starts, starts[1:] + [len(lines)])]


EVAL_PROGRESS = re.compile(r"eval episodes:[^|\r\n]*\|[^|\r\n]*\|\s*(\d+)/(\d+)")


def episodes_in_log(log_path: Path) -> int:
    """Episodes a running job has evaluated so far, from the eval's progress bar in its log (0
    when it has not begun to evaluate: it trains, or waits for another job's stage)."""
    try:
        with open(log_path, "rb") as log_file:
            log_file.seek(max(0, log_path.stat().st_size - 4096))
            tail = log_file.read().decode(errors="replace")
    except OSError:
        return 0
    found = EVAL_PROGRESS.findall(last_attempt(tail))
    return int(found[-1][0]) if found else 0


EVAL_DONE = re.compile(r"stage eval +done in ([0-9.]+) s")


def eval_seconds_in_log(log_path: Path, any_attempt: bool = False) -> float | None:
    """Seconds the eval stage of a finished job took (its last attempt's last "stage eval done in
    N s" line; any_attempt: the last of any attempt, e.g. the launch that computed a cached job)."""
    try:
        text = log_path.read_text(errors="replace")
        found = EVAL_DONE.findall(text if any_attempt else last_attempt(text))
    except OSError:
        return None
    return float(found[-1]) if found else None


STAGE_DONE = re.compile(r"stage \w+ +done in ([0-9.]+) s")


def sweep_seconds_in_log(log_path: Path) -> float | None:
    """Seconds a sweep's part computed: its trials' stages ("stage X done in N s") summed over the
    latest attempt that computed any. A relaunch that finds its trials done computes nothing in a
    few seconds, and would otherwise price the sweep's parts left at nothing."""
    try:
        text = log_path.read_text(errors="replace")
    except OSError:
        return None
    for attempt in reversed(log_attempts(text)):
        seconds = sum(float(s) for s in STAGE_DONE.findall(attempt))
        if seconds > 0:
            return seconds
    return None


def interim_reports_due(left: dict[int, int]) -> list[int]:
    """The rounds whose interim report is to be built, given each round's rows left to launch
    (`left[k]`; the last round's is the final report): every interim round but those a resume
    finds superseded, their next round's rows all done already."""
    last = max(left)
    return [k for k in range(1, last) if left[k + 1] > 0]


def next_ready(queue: list[Task], before: dict[Task, tuple[Task, ...]], ended: set[Task],
               seconds: Callable[[Task], float] = lambda task: 0.0) -> Task | None:
    """The first task of `queue` (plan order) whose chain's previous launches have ended; if it
    is a row, the ready row of its round that `seconds` prices highest (the first of equals), so
    that a round's long evaluations start first and short ones fill in at its end (a long one
    started last would leave the other worker idle). A launch waiting for its chain holds no
    worker: round k+1's rows start while the sweep's part planned before them is still running
    (a later part of the sweep would otherwise wait in a worker)."""
    ready = [t for t in queue if all(b in ended for b in before.get(t, ()))]
    if not ready or ready[0].kind != "row":
        return ready[0] if ready else None
    return max((t for t in ready if t.kind == "row" and t.round == ready[0].round), key=seconds)


class Progress:
    """The console's bar: episodes evaluated over every launch (a row's round counts its new test
    episodes, a sweep's part its trials' val episodes), running jobs' own progress included, an
    ETA, the round and the jobs running.

    The ETA is the work left, priced at each chain's own rate so far, over the jobs at once: a
    row's seconds per episode of its last finished eval (a later round only evaluates: its
    training is cached), a sweep's computed seconds per val episode of its last finished part
    (its trials fine-tune too). A chain with no finished launch yet (its training still ahead) is
    priced at the mean rate of those timed (a row at the rows' mean, once a row is timed), and the
    ETA says how many such chains there are. A best point is an evaluation (its fine-tune is the
    sweep trial's): priced at the rows' mean. A running sweep's part, whose trials' progress its
    log does not count, is credited its time so far; one not yet started whose trials its study
    holds already (a parallel sweep's launch runs the study's next trial) is priced at nothing.
    On a resume, a row or sweep part already done is timed from its log (`log_paths`): the
    launch that computed it."""

    def __init__(self, tasks: list[Task], done: set[Task], rounds: int, jobs: int = 1,
                 log_paths: dict[Task, Path] | None = None):
        self.rounds, self.jobs = rounds, max(1, jobs)
        self.left = set(tasks) - done  # launches not yet ended
        self.finished = sum(t.episodes for t in done)
        self.running: dict[Task, Path] = {}
        self.started_at: dict[Task, float] = {}  # a running sweep's part is credited its time so far
        self.seconds_per_episode: dict[str, float] = {}  # by chain
        self.trials_held: dict[str, int] = {}  # by sweep chain: its study's counted trials at a launch's end
        for task in tasks:  # in plan order: a chain's latest round done prices it
            if task in done and task.episodes > 0 and log_paths and task in log_paths:
                self.time(task, log_paths[task], any_attempt=True)
        self.bar = tqdm(total=sum(t.episodes for t in tasks), initial=self.finished, unit="ep",
                        desc="ablation", dynamic_ncols=True, smoothing=0.0,
                        bar_format="{desc}: {n_fmt}/{total_fmt} episodes |{bar}| {elapsed}{postfix}")

    def start(self, task: Task, log_path: Path) -> None:
        self.running[task] = log_path
        self.started_at[task] = time.time()

    def end(self, task: Task) -> None:
        log_path = self.running.pop(task, None)
        self.started_at.pop(task, None)
        self.finished += task.episodes
        self.left.discard(task)
        if log_path is not None and task.episodes > 0:
            self.time(task, log_path)

    def time(self, task: Task, log_path: Path, any_attempt: bool = False) -> None:
        """Price the task's chain from its log, if the log shows what it computed."""
        if task.kind == "row":
            seconds = eval_seconds_in_log(log_path, any_attempt)
        elif task.kind == "sweep":
            seconds = sweep_seconds_in_log(log_path)
        else:
            return
        if seconds is not None:
            self.seconds_per_episode[task.chain] = seconds / task.episodes

    def seconds_left(self, task: Task) -> float:
        """A launch not yet started, priced at its chain's own rate so far (0 while untimed)."""
        return task.episodes * self.seconds_per_episode.get(task.chain, 0.0)

    def eta(self, live: dict[Task, int], now: float | None = None) -> str:
        """live: the episodes running rows have evaluated; a running sweep's part (its log shows
        no episode count) is credited the seconds it has run."""
        if not self.left:
            return ""
        if not self.seconds_per_episode:
            return "ETA: once a first job is done"
        rate = self.seconds_per_episode
        guess = sum(rate.values()) / len(rate)  # a chain not yet timed: the mean rate of those timed
        rows = [r for chain, r in rate.items() if not chain.startswith(SWEEP_PREFIX)]
        eval_guess = sum(rows) / len(rows) if rows else guess  # a row's rate is its evaluation's alone
        now = time.time() if now is None else now

        def rate_of(t: Task) -> float:
            if t.kind == "best":  # a test evaluation: its fine-tune is the sweep trial's
                return eval_guess
            return rate.get(t.chain, eval_guess if t.kind == "row" else guess)

        def left(t: Task) -> float:
            if t.kind == "sweep" and t not in self.started_at and self.trials_held.get(t.chain, 0) >= t.study_trials:
                return 0.0  # its study holds its trials already (an earlier launch ran them): it adds none
            price = max(0, t.episodes - live.get(t, 0)) * rate_of(t)
            spent = now - self.started_at[t] if t.kind == "sweep" and t in self.started_at else 0.0
            return max(0.0, price - spent)

        seconds = sum(left(t) for t in self.left)
        eta = tqdm.format_interval(seconds / self.jobs)
        untimed = {t.chain for t in self.left if t.chain not in rate}
        return f"ETA {eta} ({len(untimed)} not yet timed)" if untimed else f"ETA {eta}"

    def round_label(self) -> str:
        """"round k/R": the earliest round whose rows are running. A sweep's part, planned after
        round k's rows, runs beside round k+1's, which are the round a person waits for."""
        rows = [t.round for t in self.running if t.kind == "row"]
        current = min(rows or [t.round for t in self.running], default=None)
        return f"round {current}/{self.rounds}" if current and self.rounds > 1 else "ablation"

    def refresh(self) -> None:
        live = {t: min(episodes_in_log(path), t.episodes)  # a sweep's log holds its trials' bars: credited at its end
                for t, path in list(self.running.items()) if t.kind != "sweep"}
        self.bar.n = self.finished + sum(live.values())
        self.bar.set_description_str(self.round_label(), refresh=False)
        parts = [self.eta(live)] + (["running: " + ", ".join(t.label for t in self.running)] if self.running else [])
        self.bar.set_postfix_str(", ".join(p for p in parts if p), refresh=False)
        self.bar.refresh()

    def close(self) -> None:
        self.bar.close()


class WallClock:
    """The ablation's wall time over its pieces: each invocation (piece) appends its start to
    `<log_dir>/wall_clock.json` and rewrites its last-seen time every `every` seconds, so a piece
    cut off without a word (a closed laptop, a killed session) still counts up to its last beat.
    An ablation that completes with no failed job marks the file done; the next invocation then
    starts a new one.
    `minutes()` is the sum over pieces: the ablation's wall time, the gaps between pieces left out."""

    def __init__(self, path: Path, every: float = 30.0):
        self.path, self.every = path, every
        self.pieces: list[dict] = []
        with contextlib.suppress(FileNotFoundError, ValueError, KeyError, TypeError):
            record = json.loads(path.read_text())
            if not record["done"]:
                self.pieces = [{"start": float(p["start"]), "end": float(p["end"])} for p in record["pieces"]]
        now = time.time()
        self.pieces.append({"start": now, "end": now})
        self.written = 0.0
        self.beat(force=True)

    def beat(self, force: bool = False, done: bool = False) -> None:
        now = time.time()
        self.pieces[-1]["end"] = now
        if force or done or now - self.written >= self.every:
            tmp = self.path.with_name(self.path.name + ".tmp")
            tmp.write_text(json.dumps({"done": done, "pieces": self.pieces}, indent=1))
            tmp.replace(self.path)
            self.written = now

    def minutes(self) -> float:
        self.pieces[-1]["end"] = time.time()
        return sum(p["end"] - p["start"] for p in self.pieces) / 60

    def describe(self) -> str:
        """"12.3 min" for one piece, else "75.0 min over 2 pieces (60.0 + 15.0)"."""
        total = self.minutes()
        if len(self.pieces) == 1:
            return f"{total:.1f} min"
        each = " + ".join(f"{(p['end'] - p['start']) / 60:.1f}" for p in self.pieces)
        return f"{total:.1f} min over {len(self.pieces)} pieces ({each})"


def main(overrides: list[str]) -> int:
    logging.basicConfig(level=logging.INFO, format="[%(asctime)s][%(name)s] %(message)s")
    composed.cache_clear()  # conf/ may have changed since an earlier call in this process
    cfg = exit_on_config_error(lambda: load_config(overrides))
    launcher = load_hydra_config(overrides).hydra.get("launcher")
    cluster = submitit_cluster(launcher)
    overrides = [o for o in overrides if not o.startswith(LAUNCHER_OVERRIDES)]  # not the jobs' launcher
    jobs_order = exit_on_config_error(lambda: expand_jobs(cfg))
    exit_on_config_error(lambda: check_jobs(cfg, jobs_order, overrides))
    rounds = exit_on_config_error(lambda: check_rounds(cfg))
    parallel = exit_on_config_error(lambda: parallel_sweeps(jobs_order, overrides))
    tasks = plan_rounds(jobs_order, rounds, int(cfg.ablate.sweep_trials), int(cfg.sim.splits.val.episodes), parallel)
    n_jobs = int(cfg.ablate.jobs)
    if cfg.ablate.dry_run:  # the jobs' commands, each config checked; nothing runs
        job_overrides = [o for o in overrides if not o.startswith("ablate.dry_run")]
        for task in tasks:
            print("python " + " ".join(shlex.quote(a) for a in
                                       job_command(cfg, task.job, job_overrides, None, None, task.extra)[1:]))
        return 0
    threads = max(1, int(cfg.threads) // n_jobs) if n_jobs > 1 and int(cfg.threads) > 1 else None
    log_dir = Path(str(cfg.ablate.log_dir)).expanduser().resolve()
    log_dir.mkdir(parents=True, exist_ok=True)
    log.info("ablation: %d jobs in %d round(s) (test episodes after each: %s), %d at a time%s%s; logs in %s",
             len(jobs_order), len(rounds), ", ".join(map(str, rounds)), n_jobs,
             f" ({threads} torch thread(s) each)" if threads else "",
             f", each a submitit {cluster} job" if cluster else "", log_dir)
    runner = run_job
    if cluster is not None:
        exit_on_config_error(lambda: submitit_executor(cluster, launcher, log_dir / ".submitit", "check"))
        runner = submitit_runner(cluster, launcher, log_dir / ".submitit", tqdm.write)

    failed, clock = [], WallClock(log_dir / "wall_clock.json")
    log_paths = {t: log_dir / f"{t.label.replace(':', '_').replace(' ', '_')}.log" for t in tasks}
    # a task -> what it waits for: its row's previous round, the sweep's part before (a parallel
    # sweep's trial: nothing, its point is its trial number's); a best point every part
    before: dict[Task, tuple[Task, ...]] = {}
    latest: dict[str, Task] = {}
    for task in tasks:
        if task.kind == "best":  # a second seed's best point waits for the sweep, not for the first's
            before[task] = tuple(t for t in tasks if t.kind == "sweep" and t.chain == task.chain)
            continue
        if task.kind == "sweep" and split_job(task.job)[0] in parallel:
            continue
        if task.chain in latest:
            before[task] = (latest[task.chain],)
        latest[task.chain] = task

    def best_overrides(job: str) -> list[str]:
        name, job_overrides = split_job(job)
        return [*overrides, *(o for o in job_overrides if not o.startswith("seed="))]

    def sweep_of(task: Task) -> str:
        return task.chain[len(SWEEP_PREFIX):]

    def trials_held(sweep: str, sweep_overrides: list[str]) -> int:
        """The study's counted trials (RUNNING ones too: their sweepers run beside), for the ETA."""
        from navllm.sweep.study import counted_trials

        try:
            return counted_trials(sweep_trials(sweep, sweep_overrides, Path.cwd()) or [])
        except Exception:  # noqa: BLE001 - the ETA only: a launch meets a bad study itself and reports it
            return 0

    # Launches with nothing to compute: done here, without a process each.
    cached: dict[Task, str] = {}  # task -> what the console says of it
    if cfg.ablate.reuse_check:
        for task in tasks:
            if task.kind == "sweep":
                if sweep_is_complete(sweep_of(task), best_overrides(task.job), Path.cwd(), task.study_trials):
                    cached[task] = f"its study already holds its {task.study_trials} trials"
                continue
            best = None
            if task.kind == "best":
                if not all(b in cached for b in before.get(task, ())):  # its sweep has trials to run first
                    continue
                try:
                    best = best_point(sweep_of(task), best_overrides(task.job), Path.cwd())
                except RuntimeError:  # no COMPLETE trial: play() reports it as this job's failure
                    continue
            metrics = cached_metrics(job_command(cfg, task.job, overrides, threads, best, task.extra), log_paths[task])
            if metrics is not None:
                cached[task] = f"every stage cached (success {metrics['success']:.3f})"

    interrupted = threading.Event()  # set on Ctrl-C: a task waiting for another then starts nothing
    futures: dict[Task, Future] = {}
    progress = Progress(tasks, set(cached), len(rounds), n_jobs, log_paths)

    def play(task: Task) -> tuple[int, float]:  # started once its chain's previous launch has ended
        log_path = log_paths[task]
        if interrupted.is_set():
            return 130, 0.0
        best = None
        if task.kind == "best":
            code = next((c for c in (futures[b].result()[0] for b in before[task] if b in futures) if c), 0)
            try:
                best = best_point(sweep_of(task), best_overrides(task.job), Path.cwd())
            except Exception as error:  # noqa: BLE001 - reported as this job's failure, the rest go on
                with open(log_path, "a") as out:
                    out.write(f"$ best point of {sweep_of(task)}\nsweep (exit {code}) gave no best point: {error}\n")
                return 1, 0.0
            log.info("%s: the sweep's best point is %s", task.label, " ".join(best))
        progress.start(task, log_path)
        try:
            return runner(job_command(cfg, task.job, overrides, threads, best, task.extra), log_path)
        finally:
            progress.end(task)

    left = {k: sum(1 for t in tasks if t.round == k and t.kind == "row" and t not in cached)
            for k in range(1, len(rounds) + 1)}
    reports_due = interim_reports_due(left) if cfg.ablate.report else []

    def report_round(k: int) -> None:
        """Round k's interim report, once every row's round-k launch is done."""
        try:
            report = interim_report(cfg, rounds[k - 1], overrides)
            first = report.markdown.read_text().splitlines()[0]
            tqdm.write(f"round {k} of {len(rounds)} done after {clock.describe()}: "
                       f"{report.markdown} ({first})")
        except Exception as error:  # noqa: BLE001 - an interim report never stops the ablation
            tqdm.write(f"round {k} of {len(rounds)}: no interim report ({type(error).__name__}: {error})")

    queue = [t for t in tasks if t not in cached]  # not yet started, in plan order
    ended = set(cached)
    running: dict[Future, Task] = {}
    with ThreadPoolExecutor(max_workers=n_jobs) as pool:
        for task, what in cached.items():
            tqdm.write(f"{task.label}: nothing to run, {what}")
        try:
            while queue or running:
                while len(running) < n_jobs and \
                        (task := next_ready(queue, before, ended, progress.seconds_left)) is not None:
                    queue.remove(task)
                    futures[task] = pool.submit(play, task)
                    running[futures[task]] = task
                finished, _ = wait(running, timeout=2.0, return_when=FIRST_COMPLETED)
                for future in finished:
                    task = running.pop(future)
                    ended.add(task)
                    code, minutes = future.result()
                    log_path = log_paths[task]
                    if code == 0:
                        tqdm.write(f"{task.label}: done in {minutes:.1f} min ({log_path})")
                    else:
                        failed.append(task.label)
                        tqdm.write(f"{task.label}: FAILED (exit {code}) after {minutes:.1f} min; the end of "
                                   f"{log_path}:\n{_tail(log_path)}")
                    if task.kind == "row":
                        left[task.round] -= 1
                    if task.kind == "sweep":  # a parallel sweep's launch runs the study's next trial,
                        # so the ones not yet started may find their trials run already
                        progress.trials_held[task.chain] = trials_held(sweep_of(task), best_overrides(task.job))
                while reports_due and all(left[k] == 0 for k in range(1, reports_due[0] + 1)):
                    report_round(reports_due.pop(0))
                progress.refresh()
                clock.beat()
        except KeyboardInterrupt:  # Ctrl-C: no job starts after it; the running ones get it too (one process group)
            interrupted.set()
            unstarted = [task.label for task in queue]
            tqdm.write(f"interrupted: {len(unstarted)} job(s) not started"
                       f"{' (' + ', '.join(unstarted) + ')' if unstarted else ''}; waiting for the running ones to "
                       f"stop. Run the same command again to resume: every finished stage is reused")
        finally:
            progress.close()
    if interrupted.is_set():
        clock.beat(force=True)
        log.info("ablation interrupted after %s; no report", clock.describe())
        return 130

    report = None
    if cfg.ablate.report:
        from navllm.report import build_report

        report = build_report(cfg, overrides=overrides)
    clock.beat(done=not failed)  # a rerun after a failure goes on counting
    log.info("ablation done in %s%s", clock.describe(),
             f"; failed: {', '.join(failed)}" if failed else "")
    if report is not None:
        log.info("report: %s (MLflow run %s)", report.markdown, report.run_id)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
