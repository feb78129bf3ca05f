"""The sweeper's config schema, registered as `hydra/sweeper=navllm_optuna`."""

from dataclasses import dataclass, field
from typing import Any, Dict, List, Optional

from hydra.core.config_store import ConfigStore

# navllm's keys no result depends on (no stage key holds them): changing one keeps a study
NOT_IN_TRIAL_CONFIG = ["ablate", "report", "tracking", "cache_dir", "device", "threads", "workers",
                       "eval.num_envs", "eval.block_size"]


@dataclass
class SamplerConf:
    # tpe | random | grid (every combination, covers each range) | qmc (scrambled Sobol)
    name: str = "tpe"
    # tpe/random: trial n draws from a generator seeded by (seed, n): reproducible, and
    # workers sharing a study draw different values; grid: the order of the points; qmc: the
    # scrambling
    seed: Optional[int] = None
    # TPE only
    n_startup_trials: int = 10
    multivariate: bool = False
    constant_liar: bool = False
    # grid only: values per numeric parameter, evenly spread over its range (log-spread for
    # log_float / log_int)
    points: int = 6


@dataclass
class PrunerConf:
    # median | percentile | none
    name: str = "none"
    n_startup_trials: int = 5
    n_warmup_steps: int = 0
    interval_steps: int = 1
    n_min_trials: int = 1
    # percentile only: prune below this percentile of the other trials at the same step
    percentile: float = 25.0


@dataclass
class NavllmOptunaSweeperConf:
    _target_: str = (
        "hydra_plugins.navllm_optuna_sweeper.navllm_optuna_sweeper.NavllmOptunaSweeper"
    )
    # Required. Interpolations work, e.g. mixing_weight-${profile.name}.
    study_name: Optional[str] = None
    # Any SQLAlchemy URL; null = sqlite:///<launch dir>/<study_name>.optuna.db
    storage: Optional[str] = None
    # maximize | minimize
    direction: str = "maximize"
    # The metric the jobs return (a number, or a mapping of metrics holding this key)
    objective: str = "success"
    # Total trials the study should hold (RUNNING + COMPLETE + PRUNED + FAIL, not counting
    # trials interrupted by their sweeper stopping), across all workers and launches:
    # relaunching resumes, raising it adds trials.
    n_trials: int = 10
    # The most trials this launch adds (null: until the study holds n_trials). Several
    # launches with it share a study's trials between them, e.g. navllm.ablate's sweep parts.
    launch_trials: Optional[int] = None
    # Trials handed to the launcher per batch; null = the launcher's n_jobs (joblib) or
    # array_parallelism (submitit), else 1.
    n_jobs: Optional[int] = None
    sampler: SamplerConf = field(default_factory=SamplerConf)
    pruner: PrunerConf = field(default_factory=PrunerConf)
    # Search space: {override key: "float(0, 1)" | "log_float(a, b)" | "int(a, b)" |
    # "log_int(a, b)" | "choice(a, b, ...)"} (see navllm.sweep.space)
    params: Dict[str, Any] = field(default_factory=dict)
    # Points to try first, each a mapping of searched parameters (nested like params), e.g.
    # [{model: {mix_weight: 0.8}}]; a point the study already holds is not added again.
    enqueue: List[Any] = field(default_factory=list)
    # Log a parent run per launch to MLflow (tracking.uri / tracking.experiment of the
    # composed config) and pass ++tracking.parent_run_id to every job.
    mlflow: bool = True
    # A function (dotted path) that checks a job's composed config and raises on a value that
    # cannot work; the sweeper runs it on a job at each edge of each searched range before any
    # trial exists. null: no check (an app that is not navllm's).
    config_check: Optional[str] = "navllm.validate.check_config"
    # Keys no result depends on: a study records its trials' config without them (and without
    # the searched keys and `hydra`), and refuses a launch whose config differs elsewhere.
    not_in_trial_config: List[str] = field(default_factory=lambda: list(NOT_IN_TRIAL_CONFIG))


ConfigStore.instance().store(
    group="hydra/sweeper",
    name="navllm_optuna",
    node=NavllmOptunaSweeperConf,
    provider="navllm",
)
