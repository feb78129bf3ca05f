"""The sweep loop: admit trials under the study lock, launch them, tell Optuna the outcome.

    open the study (created if absent, load_if_exists) under the study lock
    open the MLflow parent run (one per launch)
    repeat:
        admit up to n_jobs trials: under the lock, while the study holds fewer than
            n_trials trials (RUNNING + COMPLETE + PRUNED + FAIL, interrupted ones
            excepted) and this launch has admitted fewer than launch_trials,
            study.ask() one
        sample each trial's params, build its overrides, launch the batch
        tell each trial: COMPLETE (value), PRUNED (job raised optuna.TrialPruned) or
            FAIL (job raised anything else / returned no usable number)
        log the trial and the study's best so far on the parent run
    stop when no trial can be admitted

See navllm.sweep for what the jobs receive and must do.
"""
from __future__ import annotations

import contextlib
import importlib
import logging
import math
import os
import signal
import socket
import threading
import traceback
from pathlib import Path
from typing import Any, Dict, List, Mapping, Optional, Sequence

import optuna
from hydra.core.override_parser.overrides_parser import OverridesParser
from hydra.core.plugins import Plugins
from hydra.core.utils import JobReturn, JobStatus
from hydra.plugins.sweeper import Sweeper
from hydra.types import HydraContext, TaskFunction
from omegaconf import DictConfig, ListConfig, OmegaConf
from optuna.trial import TrialState

from .config import NOT_IN_TRIAL_CONFIG
from navllm.config_values import flatten
from navllm.sweep.space import Dimension, parse_space, quote
from navllm.validate import ConfigError, exit_on_config_error
from navllm.sweep.study import (
    INTERRUPTED,
    config_mismatch,
    counted_trials,
    make_pruner,
    make_sampler,
    mismatch_message,
    pick_objective,
    record_config,
    redact,
    resolve_storage,
    sqlite_path,
    study_lock,
    trial_config,
)

log = logging.getLogger(__name__)

WORKER = "navllm.worker"
DIRECTIONS = ("maximize", "minimize")


class OptunaSweeperImpl(Sweeper):
    def __init__(
        self,
        study_name: Optional[str],
        storage: Optional[str],
        direction: str,
        objective: str,
        n_trials: int,
        n_jobs: Optional[int],
        sampler: Any,
        pruner: Any,
        params: Any,
        enqueue: Any = (),
        mlflow: bool = True,
        config_check: Optional[str] = "navllm.validate.check_config",
        not_in_trial_config: Sequence[str] = NOT_IN_TRIAL_CONFIG,
        launch_trials: Optional[int] = None,
    ) -> None:
        def plain(node: Any) -> Dict[str, Any]:
            if isinstance(node, DictConfig):
                return OmegaConf.to_container(node, resolve=True)  # type: ignore[return-value]
            return dict(node or {})

        if not study_name:
            raise ValueError(
                "hydra.sweeper.study_name is not set: name the study in the sweep file "
                "(e.g. study_name: mixing_weight-${profile.name})"
            )
        if direction not in DIRECTIONS:
            raise ValueError(
                f"hydra.sweeper.direction={direction!r}: use one of {', '.join(DIRECTIONS)}"
            )
        if int(n_trials) < 1:
            raise ValueError(f"hydra.sweeper.n_trials={n_trials}: must be >= 1")
        if launch_trials is not None and int(launch_trials) < 1:
            raise ValueError(f"hydra.sweeper.launch_trials={launch_trials}: must be >= 1 (or null)")
        if n_jobs is not None and int(n_jobs) < 1:
            raise ValueError(f"hydra.sweeper.n_jobs={n_jobs}: must be >= 1 (or null)")
        self.study_name = str(study_name)
        self.storage_setting = storage
        self.direction = direction
        self.objective = str(objective)
        self.n_trials = int(n_trials)
        self.launch_trials = None if launch_trials is None else int(launch_trials)
        self.n_jobs_setting = None if n_jobs is None else int(n_jobs)
        self.sampler_spec = plain(sampler)
        self.pruner_spec = plain(pruner)
        self.dims: List[Dimension] = parse_space(plain(params))
        self.enqueue = self._parse_enqueue(enqueue)
        make_sampler(self.sampler_spec, dims=self.dims)  # fail now on a bad sampler / pruner name
        make_pruner(self.pruner_spec)
        self.use_mlflow = bool(mlflow)
        self.config_check = config_check
        self.not_in_trial_config = [str(key) for key in not_in_trial_config]
        self.tracking_uri_override: Optional[str] = None

        self.hydra_context: Optional[HydraContext] = None
        self.config: Optional[DictConfig] = None
        self.launcher = None

    def _parse_enqueue(self, points: Any) -> List[Dict[str, Any]]:
        """hydra.sweeper.enqueue as flat {param name: value} dicts, checked against the space."""
        if isinstance(points, (DictConfig, ListConfig)):
            points = OmegaConf.to_container(points, resolve=True)
        names = [d.name for d in self.dims]
        out = []
        for i, point in enumerate(points or []):
            if not isinstance(point, Mapping):
                raise ValueError(f"hydra.sweeper.enqueue[{i}]={point!r}: each point is a mapping of searched "
                                 "parameters, e.g. {model: {mix_weight: 0.8}}")
            flat = flatten(point)
            unknown = sorted(set(flat) - set(names))
            if unknown:
                raise ValueError(f"hydra.sweeper.enqueue[{i}] names {unknown}, which are not searched; "
                                 f"the searched parameters are {names}")
            out.append(flat)
        return out

    # --- Hydra API -----------------------------------------------------------------

    def setup(
        self, *, hydra_context: HydraContext, task_function: TaskFunction, config: DictConfig
    ) -> None:
        self.hydra_context = hydra_context
        self.config = config
        self.launcher = Plugins.instance().instantiate_launcher(
            hydra_context=hydra_context, task_function=task_function, config=config
        )
        self.launch_dir = Path(config.hydra.runtime.cwd)
        self.storage_url = resolve_storage(self.storage_setting, self.study_name, self.launch_dir)

    def sweep(self, arguments: List[str]) -> Dict[str, Any]:
        assert self.config is not None and self.launcher is not None
        self._reject_sweep_syntax(arguments)
        self.base_overrides = list(arguments)
        self.n_jobs = self._batch_size()

        # Compose one job's config before any trial exists: a wrong key fails here, not as
        # n_trials FAIL trials.
        example = {d.name: d.example() for d in self.dims}
        self.validate_batch_is_legal([self._job_overrides(0, example, parent_run_id="check")])
        if self.config_check:
            exit_on_config_error(lambda: self._check_space_extremes(example))

        study = exit_on_config_error(self._open_study)
        sweep_dir = Path(self.config.hydra.sweep.dir)
        sweep_dir.mkdir(parents=True, exist_ok=True)
        OmegaConf.save(self.config, sweep_dir / "multirun.yaml")

        parent = self._open_parent_run()
        log.info(
            "study %s in %s: %d of %d trials exist; %s %s over %s; %d trial(s) per batch%s",
            self.study_name, redact(self.storage_url), self._count(study), self.n_trials,
            self.direction, self.objective,
            ", ".join(f"{d.name}={d.describe()}" for d in self.dims), self.n_jobs,
            "" if self.launch_trials is None else f", at most {self.launch_trials} in this launch",
        )
        in_flight: List[optuna.trial.Trial] = []
        ran = admitted = 0
        status = "FAILED"
        sigterm = _SigtermUnwinds()
        try:
            while True:
                room = self.n_jobs if self.launch_trials is None else min(self.n_jobs, self.launch_trials - admitted)
                with sigterm.deferred():
                    batch = self._admit(study, room, in_flight) if room > 0 else []
                if not batch:
                    break
                admitted += len(batch)
                overrides = [
                    self._job_overrides(trial.number, params, parent.run_id if parent else None)
                    for trial, params in batch
                ]
                self.validate_batch_is_legal(overrides)
                # Job numbers = trial numbers (consecutive within a batch, see _admit).
                returns = self.launcher.launch(overrides, initial_job_idx=batch[0][0].number)
                with sigterm.deferred():
                    for (trial, params), ret in zip(batch, returns):
                        frozen = self._tell(study, trial, params, ret)
                        in_flight.remove(trial)
                        ran += 1
                        if parent is not None:
                            parent.log_trial(frozen, _best_trial(study))
            status = "FINISHED"
        except (KeyboardInterrupt, SystemExit):
            status = "KILLED"
            raise
        finally:
            sigterm.hold()  # no second SIGTERM in the middle of the bookkeeping
            if status != "FINISHED" and sigterm.received:
                # stopped by SIGTERM however it unwound: the handler's re-sent signal can cut the
                # except clause short, and library code can replace its SystemExit with another error
                status = "KILLED"
            for trial in in_flight:  # interrupted, or the launcher itself failed
                try:
                    self._interrupt(study, trial.number, "the sweeper stopped before the job returned")
                except Exception:  # e.g. the storage is what failed: keep the first error
                    log.exception("could not mark trial %d FAIL", trial.number)
            if parent is not None:
                parent.end(status)
            sigterm.restore()

        summary = self._summary(study, ran)
        OmegaConf.save(OmegaConf.create(summary), sweep_dir / "optimization_results.yaml")
        # a sweep that learnt nothing is no success, unless its trials still run in other launches
        if summary["best_trial"] is None and not summary["trial_states"].get("RUNNING"):
            raise SystemExit(f"navllm: study {self.study_name} has no COMPLETE trial "
                             f"({summary['trial_states']}); each trial's log is in "
                             f"{sweep_dir}/<trial number>/")
        return summary

    def _check_space_extremes(self, example: Dict[str, Any]) -> None:
        """Compose a job at each edge of each searched range and run navllm's config check on
        it: a range outside its parameter's domain fails here, not as n_trials FAIL trials."""
        module, _, name = str(self.config_check).rpartition(".")
        check_config = getattr(importlib.import_module(module), name)
        for dim in self.dims:
            for value in dim.extremes():
                overrides = self._job_overrides(0, {**example, dim.name: value}, parent_run_id="check")
                job = self.hydra_context.config_loader.load_sweep_config(self.config, overrides)
                try:
                    check_config(job)
                except ConfigError as error:
                    key = f"hydra.sweeper.params.{dim.name}"
                    raise ConfigError(key, f"{key}={dim.describe()}: a trial at {dim.name}={value!r} "
                                           f"could not run ({error}). Fix: keep the range inside what "
                                           f"{error.key} accepts") from None

    # --- study ----------------------------------------------------------------------

    def _open_study(self) -> optuna.Study:
        engine_kwargs: Dict[str, Any] = {}
        if sqlite_path(self.storage_url) is not None:
            engine_kwargs = {"connect_args": {"timeout": 60}}  # parallel local writers
        with study_lock(self.storage_url, self.study_name):
            storage = optuna.storages.RDBStorage(self.storage_url, engine_kwargs=engine_kwargs)
            study = optuna.create_study(
                study_name=self.study_name,
                storage=storage,
                direction=self.direction,
                sampler=make_sampler(self.sampler_spec, dims=self.dims),
                pruner=make_pruner(self.pruner_spec),
                load_if_exists=True,
            )
            # a study made under other defaults holds no trial of this config: refuse it
            config = trial_config(self.config, [d.name for d in self.dims], self.not_in_trial_config)
            mismatch = config_mismatch(study, config)
            if mismatch is not None:
                raise ConfigError("hydra.sweeper.study_name",
                                  mismatch_message(self.study_name, self.storage_url, mismatch))
            record_config(study, config)
            for point in self.enqueue:  # under the lock: two workers add a point once
                study.enqueue_trial(point, skip_if_exists=True)
            if study.metric_names is None:  # optuna-dashboard shows "success", not "Objective 0"
                study.set_metric_names([self.objective])
        found = study.direction.name.lower()
        if found != self.direction:
            raise ValueError(
                f"study {self.study_name!r} in {redact(self.storage_url)} was created to "
                f"{found}, but hydra.sweeper.direction={self.direction}: use another "
                "study_name or storage"
            )
        self.study_id = storage.get_study_id_from_name(self.study_name)
        self.storage = storage
        return study

    def _count(self, study: optuna.Study) -> int:
        """Trials that count towards n_trials (navllm.sweep.study.counted_trials)."""
        return counted_trials(self.storage.get_all_trials(self.study_id, deepcopy=False))

    def _interrupt(self, study: optuna.Study, number: int, reason: str) -> None:
        trial_id = self._trial_id(number)
        if self.storage.get_trial(trial_id).state != TrialState.RUNNING:
            return  # it finished after all
        self.storage.set_trial_user_attr(trial_id, INTERRUPTED, True)
        self.storage.set_trial_user_attr(trial_id, "navllm.fail_reason", reason)
        params = dict(self.storage.get_trial(trial_id).params)
        study.tell(number, state=TrialState.FAIL, skip_if_finished=True)
        # The next trial retries the same point: its job is the same command, whose stages
        # resume from what the interrupted one left in the stage cache, so it ends as an
        # uninterrupted trial would have.
        retried = retry_point(study, params)
        log.error("trial %d marked FAIL (interrupted, not counted; %s): %s", number,
                  "its point is tried again" if retried else "its point already waits or runs", reason)

    def _fail_orphans(self, study: optuna.Study) -> None:
        """RUNNING trials whose sweeper ran on this host and is gone (killed -9, a crashed
        machine restarted) would count for ever: mark them interrupted."""
        host = socket.gethostname()
        for t in self.storage.get_all_trials(
            self.study_id, deepcopy=False, states=(TrialState.RUNNING,)
        ):
            worker_host, _, pid = str(t.user_attrs.get(WORKER, "")).rpartition(":")
            if worker_host == host and pid.isdigit() and not _alive(int(pid)):
                self._interrupt(study, t.number, f"its sweeper {host}:{pid} is gone")

    def _admit(self, study: optuna.Study, n: int, in_flight: list) -> List[tuple]:
        """Create up to n trials, never letting the study exceed n_trials.

        The whole batch is created under one hold of the lock, so its trial numbers are
        consecutive: they double as Hydra job numbers (the jobs' output subdirectories),
        unique even when several workers share one sweep directory."""
        trials = []
        with study_lock(self.storage_url, self.study_name):
            self._fail_orphans(study)
            for _ in range(min(n, self.n_trials - self._count(study))):
                trial = study.ask()
                in_flight.append(trial)
                trial.set_user_attr(WORKER, f"{socket.gethostname()}:{os.getpid()}")
                trials.append(trial)
        batch = []
        for trial in trials:
            # Seed per trial (see make_sampler), then sample this trial's params.
            study.sampler = make_sampler(self.sampler_spec, trial.number, self.dims)
            params = {d.name: d.suggest(trial) for d in self.dims}
            batch.append((trial, params))
        return batch

    def _tell(
        self, study: optuna.Study, trial: optuna.trial.Trial, params: dict, ret: JobReturn
    ) -> optuna.trial.FrozenTrial:
        output_dir = OmegaConf.select(ret.hydra_cfg or {}, "hydra.runtime.output_dir")
        if output_dir:
            _set_attr(study, trial, "navllm.job_dir", str(output_dir))
        # ret.return_value would re-raise a job's exception; read the stored value.
        outcome = ret._return_value
        shown = ", ".join(f"{k}={v!r}" for k, v in params.items())
        frozen = self._frozen(trial)
        if frozen.state != TrialState.RUNNING:
            log.warning("trial %d was already marked %s elsewhere: its outcome %r is dropped",
                        trial.number, frozen.state.name, outcome)
            return frozen
        if isinstance(outcome, optuna.TrialPruned):
            study.tell(trial, state=TrialState.PRUNED)
            log.info("trial %d PRUNED (%s): %s", trial.number, shown, outcome)
        elif ret.status == JobStatus.COMPLETED:
            try:
                value = pick_objective(outcome, self.objective)
                if not math.isfinite(value):
                    raise ValueError(f"the objective {self.objective!r} is {value}")
            except ValueError as e:
                return self._fail(study, trial, shown, str(e))
            for key, metric in _numeric_metrics(outcome).items():
                _set_attr(study, trial, f"metrics.{key}", metric)
            study.tell(trial, value)
            log.info("trial %d COMPLETE %s=%.6g (%s)", trial.number, self.objective, value, shown)
        else:
            text = "".join(traceback.format_exception(outcome)) if isinstance(
                outcome, BaseException) else repr(outcome)
            log.error("trial %d raised:\n%s", trial.number, text.rstrip())
            return self._fail(study, trial, shown, f"{type(outcome).__name__}: {outcome}")
        return self._frozen(trial)

    def _fail(self, study, trial, shown: str, reason: str) -> optuna.trial.FrozenTrial:
        _set_attr(study, trial, "navllm.fail_reason", reason[:2000])
        study.tell(trial, state=TrialState.FAIL)
        log.error("trial %d FAIL (%s): %s", trial.number, shown, reason)
        return self._frozen(trial)

    def _trial_id(self, number: int) -> int:
        return self.storage.get_trial_id_from_study_id_trial_number(self.study_id, number)

    def _frozen(self, trial: optuna.trial.Trial) -> optuna.trial.FrozenTrial:
        return self.storage.get_trial(self._trial_id(trial.number))

    # --- jobs -----------------------------------------------------------------------

    def _job_overrides(
        self, number: int, params: Mapping[str, Any], parent_run_id: Optional[str]
    ) -> List[str]:
        spec = self.pruner_spec if self.pruner_spec.get("name") != "none" else {"name": "none"}
        pruner = ",".join(f"{k}:{_hydra_scalar(v)}" for k, v in spec.items())
        overrides = list(self.base_overrides)
        overrides += [d.override(params[d.name]) for d in self.dims]
        overrides += [
            f"++optuna.study_name={quote(self.study_name)}",
            f"++optuna.storage={quote(self.storage_url)}",
            f"++optuna.trial_number={number}",
            f"++optuna.objective={quote(self.objective)}",
            f"++optuna.direction={self.direction}",
            f"++optuna.pruner={{{pruner}}}",
        ]
        if parent_run_id:
            overrides.append(f"++tracking.parent_run_id={quote(parent_run_id)}")
            if self.tracking_uri_override:
                overrides.append(f"++tracking.uri={quote(self.tracking_uri_override)}")
        return overrides

    def _reject_sweep_syntax(self, arguments: Sequence[str]) -> None:
        assert self.hydra_context is not None
        parser = OverridesParser.create(config_loader=self.hydra_context.config_loader)
        for override in parser.parse_overrides(list(arguments)):
            if override.is_sweep_override():
                key = override.get_key_element()
                raise ValueError(
                    f"{override.input_line!r}: the navllm_optuna sweeper searches "
                    f"hydra.sweeper.params, not command-line sweeps; write e.g. "
                    f"hydra.sweeper.params.{key.lstrip('+~')}='choice(a, b)' or "
                    f"'float(0, 1)' instead"
                )

    def _batch_size(self) -> int:
        if self.n_jobs_setting is not None:
            return self.n_jobs_setting
        launcher_cfg = self.config.hydra.launcher
        for key in ("n_jobs", "array_parallelism"):
            value = launcher_cfg.get(key)
            if isinstance(value, int):
                return value if value >= 1 else (os.cpu_count() or 1)
        return 1

    # --- MLflow ---------------------------------------------------------------------

    def _open_parent_run(self):
        tracking = self.config.get("tracking")
        if not self.use_mlflow:
            return None
        if tracking is None or tracking.get("uri") is None or tracking.get("experiment") is None:
            log.warning("no tracking.uri / tracking.experiment in the config: no MLflow parent run")
            return None
        from ._mlflow import ParentRun

        uri = str(tracking.uri)
        path = sqlite_path(uri)
        if path is not None and path != ":memory:" and not os.path.isabs(path):
            uri = f"sqlite:///{(self.launch_dir / path).resolve()}"
            self.tracking_uri_override = uri  # jobs may run in another directory
        cfg = self.config
        tags = {
            "navllm.stage": "sweep",
            "navllm.sweep": self.study_name,
            "optuna.study_name": self.study_name,
            "optuna.storage": redact(self.storage_url),
            "navllm.sweep.worker": f"{socket.gethostname()}:{os.getpid()}",
            "navllm.sweep.overrides": " ".join(self.base_overrides)[:5000],
        }
        for key, path_ in (("navllm.profile", "profile.name"), ("navllm.variant", "variant.name")):
            value = OmegaConf.select(cfg, path_, default=None)
            if value is not None:
                tags[key] = str(value)
        params = {
            "direction": self.direction,
            "objective": self.objective,
            "n_trials": self.n_trials,
            "n_jobs": self.n_jobs,
            **{f"sampler.{k}": v for k, v in self.sampler_spec.items()},
            **{f"pruner.{k}": v for k, v in self.pruner_spec.items()},
            **{f"space.{d.name}": d.describe() for d in self.dims},
        }
        return ParentRun(uri, str(tracking.experiment), self.study_name, tags, params)

    # --- results --------------------------------------------------------------------

    def _summary(self, study: optuna.Study, ran: int) -> Dict[str, Any]:
        trials = study.get_trials(deepcopy=False)
        counts = {s.name: sum(t.state == s for t in trials) for s in TrialState}
        best = _best_trial(study)
        summary: Dict[str, Any] = {
            "study_name": self.study_name,
            "storage": redact(self.storage_url),
            "direction": self.direction,
            "objective": self.objective,
            "trials_run_by_this_launch": ran,
            "trial_states": {k: v for k, v in counts.items() if v},
            "best_trial": None if best is None else best.number,
            "best_value": None if best is None else best.value,
            "best_params": None if best is None else dict(best.params),
        }
        if best is None:
            log.info("study %s: no COMPLETE trial yet (%s)", self.study_name, summary["trial_states"])
        else:
            log.info("study %s: best trial %d, %s=%.6g, params %s (%s)", self.study_name,
                     best.number, self.objective, best.value, best.params, summary["trial_states"])
        return summary


def retry_point(study: optuna.Study, params: Dict[str, Any]) -> bool:
    """Enqueue `params` for the next trial, unless a trial already waits for or runs that
    point (two interrupted trials of one point, or another worker on it): a second copy
    would only wait on the first one's stage locks and then count as a trial of its own."""
    pending = study.get_trials(deepcopy=False, states=(TrialState.WAITING, TrialState.RUNNING))
    if any((t.system_attrs.get("fixed_params") or t.params) == params for t in pending):
        return False
    study.enqueue_trial(params, skip_if_exists=False)
    return True


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


class _SigtermUnwinds:
    """While a sweep runs, SIGTERM (kill, SLURM preemption) unwinds it like Ctrl-C, so
    in-flight trials are marked interrupted and the MLflow parent run ends KILLED.

    An exception raised by a signal handler can be swallowed (e.g. when it lands inside a
    garbage-collector callback), so the handler re-sends the signal every second until the
    sweep's cleanup begins (`hold`).

    Inside `deferred()` (the sweeper's own study and parent-run writes) a SIGTERM unwinds only
    once the block is done: raised inside a storage write, it can leave that connection
    holding sqlite's write lock, and the cleanup's own write (marking the trial interrupted)
    would wait out the 60 s busy timeout."""

    def __init__(self) -> None:
        self.timer: Optional[threading.Timer] = None
        self.received = False
        self.deferring = False
        self.pending: Optional[int] = None
        try:
            self.previous = signal.signal(signal.SIGTERM, self._handler)
        except ValueError:  # not the main thread: leave signals alone
            self.previous = None

    def _handler(self, signum, frame) -> None:
        self.received = True
        if self.deferring:
            self.pending = signum
            return
        if self.timer is not None:  # one re-send pending at a time, the one `hold` cancels
            self.timer.cancel()
        self.timer = threading.Timer(1.0, os.kill, (os.getpid(), signum))
        self.timer.daemon = True
        self.timer.start()
        raise SystemExit(128 + signum)

    @contextlib.contextmanager
    def deferred(self):
        self.deferring = True
        try:
            yield
        finally:
            self.deferring = False
            if self.pending is not None:
                signum, self.pending = self.pending, None
                self._handler(signum, None)

    def hold(self) -> None:
        if self.previous is not None:
            signal.signal(signal.SIGTERM, signal.SIG_IGN)
        if self.timer is not None:
            self.timer.cancel()

    def restore(self) -> None:
        if self.previous is not None:
            signal.signal(signal.SIGTERM, self.previous)


def _best_trial(study: optuna.Study) -> Optional[optuna.trial.FrozenTrial]:
    try:
        return study.best_trial
    except ValueError:  # no COMPLETE trial yet
        return None


def _set_attr(study: optuna.Study, trial: optuna.trial.Trial, key: str, value: Any) -> None:
    try:
        trial.set_user_attr(key, value)
    except Exception:  # finished by someone else: never fail the sweep over bookkeeping
        log.debug("could not set %s on trial %d", key, trial.number, exc_info=True)


def _numeric_metrics(outcome: Any) -> Dict[str, float]:
    if not hasattr(outcome, "items"):
        return {}
    out = {}
    for key, value in outcome.items():
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            if math.isfinite(float(value)):
                out[str(key)] = float(value)
    return out


def _hydra_scalar(value: Any) -> str:
    if value is None:
        return "null"
    if isinstance(value, bool):
        return "true" if value else "false"
    return str(value)
