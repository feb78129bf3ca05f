"""`python -m navllm.ablate [profile=small] [ablate.jobs=2] [overrides]`: the paper's whole ablation.

Runs every job in `ablate.jobs_order` (a variant or baseline from conf/variant, or
`sweep:NAME` for a sweep in sweeps/), each as its own `python -m navllm.run` process,
`ablate.jobs` of them at once, then builds the report. Jobs share upstream stages (homes,
demonstrations, the IL collector, the LLM, the observation encoder) through the stage cache,
whose per-stage lock makes a job that needs a stage another job is computing wait for it and
reuse it: nothing is computed twice. Every stage is cached, so re-running after it finished
recomputes nothing. A job that fails is reported with the tail of its log and the rest go on
(its report cell says "not run" with the command that fills it).

Each job's output goes to `<ablate.log_dir>/<job>.log`; the console shows one line per job.
With `jobs` > 1 each job gets `threads // jobs` torch threads (at least 1; the default `threads`
is 1 already), so the jobs share the cores instead of fighting over them.
"""
from __future__ import annotations

import logging
import shlex
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor, as_completed
from pathlib import Path

from hydra.errors import HydraException
from omegaconf import DictConfig
from omegaconf.errors import OmegaConfBaseException
from tqdm import tqdm

from navllm.config import load_config
from navllm.validate import ConfigError, bad_value, check_config, exit_on_config_error

log = logging.getLogger("navllm.ablate")
SWEEP_PREFIX = "sweep:"


def job_command(cfg: DictConfig, job: str, overrides: list[str], threads: int | None) -> list[str]:
    """The `python -m navllm.run` command line of one ablation job."""
    extra = [f"threads={threads}"] if threads is not None else []
    if job.startswith(SWEEP_PREFIX):
        return [sys.executable, "-m", "navllm.run", "-m", f"+sweep={job[len(SWEEP_PREFIX):]}", *overrides, *extra,
                f"hydra.sweeper.n_trials={int(cfg.ablate.sweep_trials)}"]
    return [sys.executable, "-m", "navllm.run", f"+variant={job}", *overrides, *extra]


def run_job(command: list[str], log_path: Path) -> tuple[int, float]:
    """Run one job with its output in `log_path`; returns (exit code, minutes)."""
    started = time.time()
    with open(log_path, "w") as out:
        out.write("$ " + " ".join(command[1:]) + "\n")
        out.flush()
        code = subprocess.run(command, stdout=out, stderr=subprocess.STDOUT).returncode
    return code, (time.time() - started) / 60


def _tail(path: Path, lines: int = 15) -> str:
    text = path.read_text(errors="replace").replace("\r", "\n").splitlines()
    return "\n".join("    " + line for line in text[-lines:])


def job_config(job: str, overrides: list[str]) -> DictConfig:
    """The composed config the job's `navllm.run` process will see (its sweep's base config for a
    sweep job)."""
    choice = f"+sweep={job[len(SWEEP_PREFIX):]}" if job.startswith(SWEEP_PREFIX) else f"+variant={job}"
    return load_config([choice, *overrides])


def check_jobs(cfg: DictConfig, jobs_order: list[str], overrides: list[str]) -> None:
    """Every job's config passes navllm.validate before the first job starts: a bad override
    fails the ablation in seconds, not after the jobs before the one it breaks."""
    if int(cfg.ablate.jobs) < 1:
        raise bad_value("ablate.jobs", cfg.ablate.jobs, "run at least 1 job at a time", "set ablate.jobs=1 or more")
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
    cfg = exit_on_config_error(lambda: load_config(overrides))
    jobs_order = [str(j) for j in cfg.ablate.jobs_order]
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
    log.info("ablation: %d jobs, %d at a time%s; logs in %s", len(jobs_order), n_jobs,
             f" ({threads} torch thread(s) each)" if threads else "", log_dir)

    failed, started = [], time.time()
    with ThreadPoolExecutor(max_workers=n_jobs) as pool, tqdm(total=len(jobs_order), desc="ablation",
                                                                unit="job") as bar:
        futures = {}
        for job in jobs_order:  # the pool starts them in this order as workers free up
            log_path = log_dir / f"{job.replace(':', '_')}.log"
            futures[pool.submit(run_job, job_command(cfg, job, overrides, threads), log_path)] = (job, log_path)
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
