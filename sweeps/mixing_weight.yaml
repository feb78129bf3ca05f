# @package _global_
# The mixing-weight sweep (paper: the LLM's target is mix_weight * P_SOTA + (1 - mix_weight)
# * P_gt, 0.8 in the paper): success on VAL at six weights spread over [0, 1] (a grid, so the
# figure covers the range; 0.8 is one of its points, whose stages are the full variant's).
# The ablation then evaluates the best weight on test (`best:mixing_weight` in conf/ablate).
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

eval:
  split: val                    # tuning happens on val; the tables read test

hydra:
  sweeper:
    study_name: mixing_weight-${profile.name}   # one study per profile
    storage: null               # null: sqlite:///<launch dir>/<study_name>.optuna.db
    direction: maximize
    objective: success          # val success (the key of the metrics run.py returns)
    n_trials: 6                 # the grid's six points
    n_jobs: null                # trials per batch: the launcher's n_jobs / array_parallelism, else 1
    sampler:
      name: grid                # tpe | random | grid | qmc (sweeps/README.md)
      seed: 0
      points: 6                 # 0, 0.2, 0.4, 0.6, 0.8, 1
    pruner:
      name: none                # every weight's point needs its whole val evaluation
    params:                     # nested keys = dotted override keys (model.mix_weight), so
      model:                    # "hydra.sweeper.params.model.mix_weight='float(0.2, 0.9)'"
        mix_weight: float(0.0, 1.0)   # narrows it from the command line
    enqueue: []                 # points tried first (e.g. - model: {mix_weight: 0.8})
