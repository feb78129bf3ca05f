# @package _global_
# Does Ours improve with data? (issue 36) Val success and SoftSPL of `full` fine-tuned on the
# first N train demonstrations, at sizes spanning 16x; the budget stays in epochs over those
# pairs (training.finetune.epochs), so a larger set also draws proportionally more pairs.
# The report draws the figure (figures/finetune_data.png, IL's val success as the reference
# line) once these trials and an IL val run exist. Not part of the default ablation.
#
#   python -m navllm.run -m +sweep=finetune_data profile=small          # 25, 100, 400 demos
#   python -m navllm.run -m +variant=il profile=small eval.split=val     # IL's reference line
#   python -m navllm.run -m +sweep=finetune_data profile=tiny "hydra.sweeper.params.training.finetune.episodes='choice(8, 32, 128)'"
#
# small's train split holds 400 demonstrations (tiny's 128): 1/16, 1/4 and all of them.
# The largest point is the default's training: it reuses `full`'s examples and fine-tune.
defaults:
  - /variant: full
  - override /hydra/sweeper: navllm_optuna
  - _self_

eval:
  split: val

training:
  finetune:
    iterations: null

hydra:
  sweeper:
    study_name: finetune_data-${profile.name}
    storage: null
    direction: maximize
    objective: success
    n_trials: 3                 # every size once (grid)
    n_jobs: null
    sampler:
      name: grid
      seed: 0
    pruner:
      name: none
    params:
      training:
        finetune:
          episodes: choice(25, 100, 400)
    enqueue: []
