# @package _global_
# Ours' fine-tuning budget, chosen on VAL (issue 36): epochs over every train demonstration's
# pairs, the learning rate and how minibatches draw their pairs. Objective: val success; each
# trial also keeps the fine-tuned model's held-out teacher-forced figures (heldout/nll,
# heldout/stop_recall, heldout/follow_rate, ... and the soft-token shuffle/*) as Optuna user
# attrs `metrics.heldout/...` (the sweeper stores every number the job returns).
#
#   python -m navllm.run -m +sweep=finetune_budget profile=small
#   python -m navllm.run -m +sweep=finetune_budget profile=tiny hydra.sweeper.n_trials=1   # a smoke test
#
# The chosen point becomes the profile's training.finetune defaults, which every fine-tuned
# variant shares (Table 2 and Table 3 compare like with like). This file picks the variant (full).
defaults:
  - /variant: full
  - override /hydra/sweeper: navllm_optuna
  - _self_

eval:
  split: val                    # tuning happens on val; the tables read test

training:
  finetune:
    iterations: null            # the budget is in epochs (the paper profile states iterations)

hydra:
  sweeper:
    study_name: finetune_budget-${profile.name}
    storage: null               # null: sqlite:///<launch dir>/<study_name>.optuna.db
    direction: maximize
    objective: success
    n_trials: 10                # of the 3 x 3 x 2 grid's 18 points: the default, 4 random ones, then
                                # TPE's; at small a 4-epoch trial holds a core for ~1 h
    n_jobs: null
    sampler:
      name: tpe
      seed: 0
      n_startup_trials: 4
      # two workers on one study: a running trial counts as a bad one, so the other worker
      # draws elsewhere (plain TPE tends to give both the same point of these 18)
      constant_liar: true
    pruner:
      name: none                # each trial's val evaluation is what is compared
    params:
      training:
        finetune:
          epochs: choice(1, 2, 4)
          lr: choice(1e-4, 3e-4, 1e-3)
          sampling: choice(uniform, stop_oversample)
    enqueue:                    # small's default first
      - training: {finetune: {epochs: 2, lr: 3.0e-4, sampling: uniform}}
