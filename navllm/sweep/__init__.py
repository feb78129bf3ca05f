"""The job's side of a sweep: `reporter(cfg)` and `TrialPruned`.

A sweep is launched by navllm's Hydra sweeper (hydra_plugins/navllm_optuna_sweeper):

    python -m navllm.run -m +sweep=mixing_weight profile=tiny hydra.sweeper.n_trials=3

The sweeper asks Optuna for a trial, then launches a job (in its own process, a joblib
worker or a SLURM task) with the trial's parameters as overrides plus:

    ++optuna.study_name=NAME ++optuna.storage=URL ++optuna.trial_number=N ++optuna.objective=METRIC ++optuna.direction=maximize|minimize
    ++optuna.pruner={name:median,n_startup_trials:...}
    ++tracking.parent_run_id=RUN_ID      (the sweep's MLflow parent run)
    ++tracking.uri=URI                   (only when a relative sqlite path was made absolute)

Protocol for the job (navllm/run.py):

1. Return the objective from the `@hydra.main` function: either a number, or a mapping of
   metrics that holds `optuna.objective` (e.g. the eval metrics dict
   `{"success": ..., "spl": ...}`). A mapping is better: the sweeper records every numeric
   metric on the trial (user attrs) and on the MLflow parent run (`trial.<metric>`).
2. During evaluation, call `trial = reporter(cfg)` once, then `trial.report(step, value)`
   after every block of episodes (step = episodes done, an int that grows; value = the
   running objective, or a metrics mapping holding it). Outside a sweep this is a no-op.
3. `report` raises `navllm.sweep.TrialPruned` when the pruner says stop. Let it propagate
   out of the `@hydra.main` function: do not catch it (or re-raise it after cleanup, e.g.
   after ending an MLflow run with status KILLED). Hydra records the exception in the
   job's JobReturn, which goes back to the sweeper even across processes, and the sweeper
   tells Optuna PRUNED. Any other exception makes the trial FAIL; the sweep goes on.
4. Nothing else: the job never calls `study.tell`; the sweeper owns the trial's state.

Counting: `hydra.sweeper.n_trials` is the total number of trials the *study* should hold:
RUNNING, COMPLETE, PRUNED and FAIL alike, except trials *interrupted* by their sweeper
stopping (Ctrl-C, SIGTERM, a launcher error, or a sweeper killed -9 and found dead by the
next launch on the same host): those are FAIL with user attr `navllm.interrupted=True`, are
not counted, and their point is enqueued again (the next trial retries it). Every worker creates trials only while the study holds fewer than
n_trials, under a lock shared through the storage, so any number of workers on one study
stop at exactly n_trials. Relaunching the same sweep resumes it up to n_trials; raise
n_trials to add trials to an existing study.

Each trial records user attrs `navllm.worker` (host:pid of its sweeper), `navllm.job_dir`
(the job's Hydra output dir, `<hydra.sweep.dir>/<trial number>`), `metrics.<name>` (the
numeric metrics the job returned) and, for FAIL, `navllm.fail_reason`.
"""
from __future__ import annotations

import logging
from typing import Any

import optuna

from navllm.sweep.study import make_pruner, pick_objective

log = logging.getLogger(__name__)

__all__ = ["TrialPruned", "Reporter", "TrialReporter", "reporter"]


class TrialPruned(optuna.TrialPruned):
    """Raised by `Reporter.report` when the trial should stop; let it leave the job."""


class Reporter:
    """Outside a sweep: reports go nowhere and nothing is ever pruned."""

    active = False
    trial_number: int | None = None

    def report(self, step: int, value: Any) -> None:
        return None

    def should_prune(self) -> bool:
        return False


class TrialReporter(Reporter):
    """Reports intermediate values to the Optuna trial the sweeper created for this job."""

    active = True

    def __init__(self, trial: optuna.trial.Trial, objective: str) -> None:
        self.trial = trial
        self.objective = objective
        self.trial_number = trial.number

    def report(self, step: int, value: Any) -> None:
        number = pick_objective(value, self.objective)
        self.trial.report(number, int(step))
        if self.trial.should_prune():
            log.info("optuna trial %d pruned at step %d (%s %.4g)",
                     self.trial_number, step, self.objective, number)
            raise TrialPruned(
                f"trial {self.trial_number} pruned at step {step} ({self.objective} {number:.4g})"
            )

    def should_prune(self) -> bool:
        return self.trial.should_prune()


def reporter(cfg: Any) -> Reporter:
    """The job's reporter: bound to its Optuna trial inside a sweep, else a no-op."""
    opt = cfg.get("optuna") if hasattr(cfg, "get") else None
    if not opt or opt.get("trial_number") is None:
        return Reporter()
    storage = optuna.storages.get_storage(str(opt.storage))
    study = optuna.load_study(
        study_name=str(opt.study_name),
        storage=storage,
        sampler=optuna.samplers.RandomSampler(),  # the job never samples
        pruner=make_pruner(opt.get("pruner")),
    )
    number = int(opt.trial_number)
    trial_id = storage.get_trial_id_from_study_id_trial_number(
        storage.get_study_id_from_name(str(opt.study_name)), number
    )
    frozen = storage.get_trial(trial_id)
    if frozen.state != optuna.trial.TrialState.RUNNING:
        log.warning(
            "optuna trial %d of study %s is %s, not RUNNING (a job re-run by hand?): "
            "its reports are ignored", number, opt.study_name, frozen.state.name,
        )
        return Reporter()
    log.info("reporting to optuna trial %d of study %s", number, opt.study_name)
    return TrialReporter(optuna.trial.Trial(study, trial_id), str(opt.get("objective") or "success"))
