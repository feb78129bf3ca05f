"""`python -m navllm.ablate [profile=small] [ablate.jobs=2] [overrides]`: the paper's whole ablation.

Runs every job in `ablate.jobs_order`, each as its own `python -m navllm.run` process: a variant
or baseline from conf/variant, optionally with overrides (`il eval.mode=argmax`), `sweep:NAME` for
a sweep in sweeps/ (its trials evaluate on val), or `best:NAME`, which waits for that sweep and
evaluates its best point on test. Every job but a sweep runs once per training seed in
`ablate.seeds` (`seed=S`); the sweep tunes at the first seed. Jobs run
`ablate.jobs` of them at once, then builds the report. Jobs share upstream stages (homes,
demonstrations, the IL collector, the LLM, the observation encoder) through the stage cache,
whose per-stage lock makes a job that needs a stage another job is computing wait for it and
reuse it: nothing is computed twice. Every stage is cached, so re-running after it finished
recomputes nothing, and a job whose stages are all cached is not even launched: before the
first job starts, each job's pipeline runs here under `stage_cache.reuse_only()` (~0.1 s a
job), and a sweep whose study already holds its trials is not
relaunched (`ablate.reuse_check: false` launches every job). A job that fails is reported with
the tail of its log and the rest go on (its report cell says "not run" with the command that
fills it).

Each job's output goes to `<ablate.log_dir>/<job>.log`; the console shows one line per job.
Ctrl-C stops the ablation (exit 130): no job starts after it, the running ones stop on the same
signal (they share its process group), and the same command resumes, every finished stage reused.
With `jobs` > 1 each job gets `threads // jobs` torch threads (at least 1; the default `threads`
is 1 already), so the jobs share the cores instead of fighting over them.

Where the jobs run: by default each is a local process, forked from a job server that imported
torch, transformers, MLflow, Hydra and the pipeline once (navllm.processes.run_module_as_job: it
runs `navllm.run` as `python -m` would, without ~4 s of imports per job). `hydra/launcher=slurm`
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
import logging
import shlex
import sys
import threading
import time
from concurrent.futures import Future, ThreadPoolExecutor, as_completed
from pathlib import Path
from typing import Callable

from hydra.errors import HydraException
from omegaconf import DictConfig, OmegaConf
from omegaconf.errors import OmegaConfBaseException
from tqdm import tqdm

from navllm.config import load_config, load_hydra_config
from navllm.processes import run_module_as_job, start_job_server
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
                best: list[str] | None = None) -> list[str]:
    """The `python -m navllm.run` command line of one ablation job (`best`: a `best:` job's
    overrides, read from its sweep's study once it finished)."""
    name, job_overrides = split_job(job)
    extra = [f"threads={threads}"] if threads is not None else []
    if name.startswith(SWEEP_PREFIX):
        return [sys.executable, "-m", "navllm.run", "-m", f"+sweep={name[len(SWEEP_PREFIX):]}", *overrides,
                *job_overrides, *extra, f"hydra.sweeper.n_trials={int(cfg.ablate.sweep_trials)}"]
    if name.startswith(BEST_PREFIX):  # the sweep's variant at its best point, on test
        variant = str(sweep_variant(name[len(BEST_PREFIX):], overrides))
        return [sys.executable, "-m", "navllm.run", f"+variant={variant}", *overrides, *job_overrides,
                *(best or ["<the sweep's best point>"]), *extra]
    return [sys.executable, "-m", "navllm.run", f"+variant={name}", *overrides, *job_overrides, *extra]


def sweep_config(sweep: str, overrides: list[str]) -> DictConfig:
    """A sweep's composed config, its `hydra.sweeper` node included."""
    from hydra import compose, initialize_config_dir

    from navllm.config import CONF_DIR, register_schemas

    register_schemas()
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        return compose(config_name="config", overrides=[f"+sweep={sweep}", *overrides], return_hydra_config=True)


def sweep_variant(sweep: str, overrides: list[str]) -> str:
    return str(sweep_config(sweep, overrides).variant.name)


def best_point(sweep: str, overrides: list[str], launch_dir: Path) -> list[str]:
    """The best COMPLETE trial's parameters of a sweep's study, as overrides (`model.mix_weight=0.8`).

    Ties (the same objective value) go to the trial at the variant's own values (the composed
    config's, e.g. full's mix_weight 0.8, which its own job evaluates on test), else to the lowest
    point: the report's rule for the chosen weight, so the two agree. Optuna's best_trial would
    take the first tied trial, and a grid's order is random."""
    import optuna

    from navllm.sweep.study import resolve_storage

    cfg = sweep_config(sweep, overrides)
    sweeper = cfg.hydra.sweeper
    storage = resolve_storage(sweeper.storage, str(sweeper.study_name), launch_dir)
    study = optuna.load_study(study_name=str(sweeper.study_name), storage=storage)
    done = [t for t in study.trials if t.state == optuna.trial.TrialState.COMPLETE]
    if not done:
        raise RuntimeError(f"sweep {sweep}: no COMPLETE trial in study {sweeper.study_name}; run the sweep first")
    sign = 1.0 if study.direction == optuna.study.StudyDirection.MAXIMIZE else -1.0
    top = max(sign * t.value for t in done)
    tied = [t for t in done if sign * t.value >= top - 1e-12]

    def at_own_values(trial) -> bool:
        return all(_same_value(value, OmegaConf.select(cfg, name)) for name, value in trial.params.items())

    own = [t for t in tied if at_own_values(t)]
    best = own[0] if own else min(tied, key=lambda t: [value for _, value in sorted(t.params.items())])
    return [f"{name}={value}" for name, value in sorted(best.params.items())]


def _same_value(trial_value, config_value) -> bool:
    """A trial's parameter equals the config's value (floats within the report's same_weight 1e-9)."""
    if isinstance(trial_value, float) and isinstance(config_value, (int, float)):
        return abs(trial_value - float(config_value)) <= 1e-9
    return trial_value == config_value


def sweep_is_complete(sweep: str, overrides: list[str], launch_dir: Path, n_trials: int) -> bool:
    """Whether relaunching the sweep would add no trial: its study holds n_trials counted trials
    and none of them is still RUNNING (its sweeper may be alive elsewhere, or dead and due to be
    replaced by the next launch)."""
    import optuna

    from navllm.sweep.study import counted_trials, resolve_storage

    sweeper = sweep_config(sweep, overrides).hydra.sweeper
    storage = resolve_storage(sweeper.storage, str(sweeper.study_name), launch_dir)
    try:
        trials = optuna.load_study(study_name=str(sweeper.study_name), storage=storage).get_trials(deepcopy=False)
    except KeyError:  # no study of that name yet
        return False
    running = any(t.state == optuna.trial.TrialState.RUNNING for t in trials)
    return not running and counted_trials(trials) >= n_trials


@contextlib.contextmanager
def navllm_logs_to(log_path: Path):
    """navllm's log records (the stages' "reused" lines) into `log_path`, not the console."""
    logger = logging.getLogger("navllm")
    handler = logging.FileHandler(log_path, mode="w")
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
    """Run one job with its output in `log_path`; returns (exit code, minutes). Called here by
    the local runner, or inside a submitit job (then `cwd` is the launch directory). The job's
    process is forked from a server that imported its heavy dependencies once
    (navllm.processes.run_module_as_job): a cached job's whole run ~1.1 s instead of ~4.8 s."""
    started = time.time()
    log_path.write_text("$ " + " ".join(command[1:]) + "\n")
    code = run_module_as_job(command, log_path, cwd)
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


def main(overrides: list[str]) -> int:
    logging.basicConfig(level=logging.INFO, format="[%(asctime)s][%(name)s] %(message)s")
    composed.cache_clear()  # conf/ may have changed since an earlier call in this process
    cfg = exit_on_config_error(lambda: load_config(overrides))
    launcher = load_hydra_config(overrides).hydra.get("launcher")
    cluster = submitit_cluster(launcher)
    overrides = [o for o in overrides if not o.startswith(LAUNCHER_OVERRIDES)]  # not the jobs' launcher
    jobs_order = exit_on_config_error(lambda: expand_jobs(cfg))
    exit_on_config_error(lambda: check_jobs(cfg, jobs_order, overrides))
    n_jobs = int(cfg.ablate.jobs)
    if cfg.ablate.dry_run:  # the jobs' commands, each config checked; nothing runs
        job_overrides = [o for o in overrides if not o.startswith("ablate.dry_run")]
        for job in jobs_order:
            print("python " + " ".join(shlex.quote(a) for a in job_command(cfg, job, job_overrides, None)[1:]))
        return 0
    threads = max(1, int(cfg.threads) // n_jobs) if n_jobs > 1 and int(cfg.threads) > 1 else None
    log_dir = Path(str(cfg.ablate.log_dir)).expanduser().resolve()
    log_dir.mkdir(parents=True, exist_ok=True)
    log.info("ablation: %d jobs, %d at a time%s%s; logs in %s", len(jobs_order), n_jobs,
             f" ({threads} torch thread(s) each)" if threads else "",
             f", each a submitit {cluster} job" if cluster else "", log_dir)
    runner = run_job
    if cluster is None:
        start_job_server()  # it imports the jobs' dependencies on another core while the checks below run
    else:
        exit_on_config_error(lambda: submitit_executor(cluster, launcher, log_dir / ".submitit", "check"))
        runner = submitit_runner(cluster, launcher, log_dir / ".submitit", tqdm.write)

    failed, started = [], time.time()
    sweep_done: dict[str, Future] = {}  # sweep name -> its job's future, which best: jobs wait on
    log_paths = {job: log_dir / f"{job.replace(':', '_').replace(' ', '_')}.log" for job in jobs_order}

    def best_overrides(job: str) -> list[str]:
        name, job_overrides = split_job(job)
        return [*overrides, *(o for o in job_overrides if not o.startswith("seed="))]

    # Jobs with nothing to compute: done here, without a process each.
    cached: dict[str, str] = {}  # job -> what the console says of it
    if cfg.ablate.reuse_check:
        for job in jobs_order:
            name, job_overrides = split_job(job)
            if name.startswith(SWEEP_PREFIX):
                sweep = name[len(SWEEP_PREFIX):]
                if sweep_is_complete(sweep, best_overrides(job), Path.cwd(), int(cfg.ablate.sweep_trials)):
                    cached[job] = f"its study already holds its {int(cfg.ablate.sweep_trials)} trials"
                    sweep_done[sweep] = Future()
                    sweep_done[sweep].set_result((0, 0.0))
                continue
            best = None
            if name.startswith(BEST_PREFIX):
                if name[len(BEST_PREFIX):] not in sweep_done:  # its sweep has trials to run first
                    continue
                try:
                    best = best_point(name[len(BEST_PREFIX):], best_overrides(job), Path.cwd())
                except RuntimeError:  # no COMPLETE trial: play() reports it as this job's failure
                    continue
            metrics = cached_metrics(job_command(cfg, job, overrides, threads, best), log_paths[job])
            if metrics is not None:
                cached[job] = f"every stage cached (success {metrics['success']:.3f})"

    interrupted = threading.Event()  # set on Ctrl-C: a best: job waiting for its sweep then starts nothing

    def play(job: str, log_path: Path) -> tuple[int, float]:
        name, job_overrides = split_job(job)
        best = None
        if name.startswith(BEST_PREFIX):
            sweep = name[len(BEST_PREFIX):]
            code, _ = sweep_done[sweep].result()  # the sweep before it in jobs_order has been submitted
            if interrupted.is_set():
                return 130, 0.0
            try:
                best = best_point(sweep, best_overrides(job), Path.cwd())
            except Exception as error:  # noqa: BLE001 - reported as this job's failure, the rest go on
                log_path.write_text(f"sweep {sweep} (exit {code}) gave no best point: {error}\n")
                return 1, 0.0
            log.info("%s: the sweep's best point is %s", job, " ".join(best))
        return runner(job_command(cfg, job, overrides, threads, best), log_path)

    with ThreadPoolExecutor(max_workers=n_jobs) as pool, tqdm(total=len(jobs_order), desc="ablation",
                                                                unit="job") as bar:
        for job, what in cached.items():
            tqdm.write(f"{job}: nothing to run, {what}")
            bar.update(1)
        futures = {}
        for job in (j for j in jobs_order if j not in cached):  # started in this order as workers free up
            log_path = log_paths[job]
            future = pool.submit(play, job, log_path)
            futures[future] = (job, log_path)
            if job.startswith(SWEEP_PREFIX):
                sweep_done[split_job(job)[0][len(SWEEP_PREFIX):]] = future
        try:
            for future in as_completed(futures):
                job, log_path = futures[future]
                code, minutes = future.result()
                if code == 0:
                    tqdm.write(f"{job}: done in {minutes:.1f} min ({log_path})")
                else:
                    failed.append(job)
                    tqdm.write(f"{job}: FAILED (exit {code}) after {minutes:.1f} min; the end of {log_path}:\n"
                               f"{_tail(log_path)}")
                bar.update(1)
        except KeyboardInterrupt:  # Ctrl-C: no job starts after it; the running ones get it too (one process group)
            interrupted.set()
            unstarted = [job for future, (job, _) in futures.items() if future.cancel()]
            tqdm.write(f"interrupted: {len(unstarted)} job(s) not started"
                       f"{' (' + ', '.join(unstarted) + ')' if unstarted else ''}; waiting for the running ones to "
                       f"stop. Run the same command again to resume: every finished stage is reused")
    if interrupted.is_set():
        log.info("ablation interrupted after %.1f min; no report", (time.time() - started) / 60)
        return 130

    report = None
    if cfg.ablate.report:
        from navllm.report import build_report

        report = build_report(cfg)
    log.info("ablation done in %.1f min%s", (time.time() - started) / 60,
             f"; failed: {', '.join(failed)}" if failed else "")
    if report is not None:
        log.info("report: %s (MLflow run %s)", report.markdown, report.run_id)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
