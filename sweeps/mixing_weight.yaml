# @package _global_
# The mixing-weight sweep (paper: the LLM's target is mix_weight * P_SOTA + (1 - mix_weight)
# * P_gt, 0.8 in the paper): search model.mix_weight in [0, 1] for the best val success.
#
#   python -m navllm.run -m +sweep=mixing_weight profile=tiny hydra.sweeper.n_trials=3
#   ... hydra/launcher=local_parallel        # parallel trials on this machine (joblib)
#   ... hydra/launcher=slurm                 # one SLURM task per trial (submitit)
#   ... hydra.sweeper.storage=postgresql+psycopg2://user@host/db   # many machines, one study
#
# This file picks the variant (full): do not add +variant=... to the command.
# n_trials is the study's total: relaunching resumes, a larger n_trials adds trials.
defaults:
  - /variant: full
  - override /hydra/sweeper: navllm_optuna
  - _self_

hydra:
  sweeper:
    study_name: mixing_weight-${profile.name}   # one study per profile
    storage: null               # null: sqlite:///<launch dir>/<study_name>.optuna.db
    direction: maximize
    objective: success          # val success (the key of the metrics run.py returns)
    n_trials: 12
    n_jobs: null                # trials per batch: the launcher's n_jobs / array_parallelism, else 1
    sampler:
      name: tpe
      seed: 0
      n_startup_trials: 4       # random trials before TPE models the history
    pruner:
      name: median              # stop a trial whose running success is below the median
      n_startup_trials: 3       # of the finished trials at the same number of episodes
      n_warmup_steps: 0
      interval_steps: 1
    params:                     # nested keys = dotted override keys (model.mix_weight), so
      model:                    # "hydra.sweeper.params.model.mix_weight='float(0.2, 0.9)'"
        mix_weight: float(0.0, 1.0)   # narrows it from the command line
    enqueue:                    # the paper's w first: its stages are the full variant's (cached)
      - model: {mix_weight: 0.8}
