# @package training.il
# PIRLNav behaviour cloning (navllm/training/il.py; ILTrainConfig there is the schema).
# Defaults are PIRLNav's optimiser; the budget (updates, batch_episodes) is set per profile.
defaults:
  - il_schema
  - _self_

updates: 20000              # optimizer updates, each over rollout_length x batch_episodes steps
batch_episodes: 8           # episodes replayed in parallel (streams)
rollout_length: 64          # truncated BPTT window; the GRU state is carried across windows
lr: 2.5e-3                  # AdamW, decayed linearly to 0 over `updates` (PIRLNav 1e-3; our
                            # budgets are ~10^2x shorter: 2.5e-3 fits more in them)
eps: 1.0e-5
weight_decay: 0.0
max_grad_norm: 0.2
lr_decay: true
inflection_coef: null       # null: 1 / inflection rate of the demos (~3.5 on HM3D human demos)
checkpoint_every: 100       # updates between resumable checkpoints in the stage workdir
keep_checkpoints: 2
seed: ${seed}
