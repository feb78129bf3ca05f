"""The sweep's MLflow parent run (one per launch of the sweeper).

Uses an explicit MlflowClient, never the fluent API: no run is left "active" in this
process, so jobs that the basic launcher runs in-process start their own runs freely.

Parent run: tags `navllm.stage=sweep`, `navllm.sweep=<study>`, the sweep settings as
params, and after every trial (step = trial number):
    metrics  trial_state   Optuna TrialState value: 1 COMPLETE, 2 PRUNED, 3 FAIL
             trial_value   the trial's objective (a pruned trial: its last report)
             trial.<m>     every numeric metric the job returned (COMPLETE trials)
             best_value    the study's best objective so far (all workers)
    tags     best.trial_number, best.value, best.params (JSON), best.param.<name>
"""
from __future__ import annotations

import contextlib
import json
import logging
import time
from typing import Any, Dict, Iterator

from navllm.locks import file_lock
from navllm.sweep.study import redact, sqlite_path

log = logging.getLogger(__name__)


@contextlib.contextmanager
def _first_writer_lock(uri: str) -> Iterator[None]:
    """Serialise MLflow's schema creation on a local sqlite file (REFERENCE: concurrent
    first-time writers race on it); other stores need no lock."""
    path = sqlite_path(uri)
    if path is None or path == ":memory:":
        yield
        return
    with file_lock(path + ".lock"):
        yield


class ParentRun:
    def __init__(
        self, uri: str, experiment: str, study_name: str, tags: Dict[str, str],
        params: Dict[str, Any],
    ) -> None:
        from mlflow.entities import Param
        from mlflow.tracking import MlflowClient

        from navllm.tracking.mlflow_store import get_or_create_experiment, prepare_store

        prepare_store(uri)
        self.client = MlflowClient(tracking_uri=uri)
        with _first_writer_lock(uri):
            experiment_id = get_or_create_experiment(self.client, experiment)
        run = self.client.create_run(experiment_id, run_name=f"sweep/{study_name}", tags=tags)
        self.run_id = run.info.run_id
        self.client.log_batch(
            self.run_id, params=[Param(k, str(v)[:6000]) for k, v in params.items()]
        )
        log.info("MLflow parent run %s in experiment %r at %s", self.run_id, experiment,
                 redact(uri))

    def log_trial(self, trial, best) -> None:
        from mlflow.entities import Metric, RunTag

        now = int(time.time() * 1000)
        step = int(trial.number)
        metrics = [Metric("trial_state", float(trial.state.value), now, step)]
        if trial.value is not None:
            metrics.append(Metric("trial_value", float(trial.value), now, step))
        for key, value in trial.user_attrs.items():
            if key.startswith("metrics."):
                metrics.append(Metric("trial." + key[len("metrics."):], float(value), now, step))
        tags = []
        if best is not None:
            metrics.append(Metric("best_value", float(best.value), now, step))
            tags = [
                RunTag("best.trial_number", str(best.number)),
                RunTag("best.value", repr(float(best.value))),
                RunTag("best.params", json.dumps(best.params, sort_keys=True, default=str)),
                *(RunTag(f"best.param.{k}", str(v)) for k, v in best.params.items()),
            ]
        try:
            self.client.log_batch(self.run_id, metrics=metrics, tags=tags)
        except Exception:  # tracking trouble must not lose the sweep
            log.warning("could not log trial %d on the MLflow parent run", step, exc_info=True)

    def end(self, status: str) -> None:
        try:
            self.client.set_terminated(self.run_id, status=status)
        except Exception:
            log.warning("could not end the MLflow parent run %s", self.run_id, exc_info=True)

