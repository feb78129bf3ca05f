# @package training.finetune
# NavLLM fine-tuning (navllm/training/finetune.py; FinetuneConfig there is the schema).
# Defaults are the paper's budget, which it states in iterations: 80k of 6 observation-action
# pairs, touching 4.8k-9.6k demonstrations. The tiny and small profiles state theirs in epochs
# over every train demonstration's pairs (pairs_per_epoch comes from the data and is logged).
defaults:
  - finetune_schema
  - _self_

episodes: 9600        # demonstrations whose steps form the training set (null: every train demo)
epochs: null          # passes over the training pairs; iterations = ceil(epochs * pairs / batch_size) ...
iterations: 80000     # ... when this is null; a fixed count (the paper's) wins over epochs
batch_size: 6
lr: 1.0e-4            # AdamW; linear warm-up, then linear decay to 0
warmup: 100
weight_decay: 0.0
max_grad_norm: 1.0
checkpoint_every: 500 # resumable checkpoints in the stage workdir
log_every: 50
seed: ${seed}
# uniform (the paper: every pair alike; each epoch one seeded shuffle) | inflection (PIRLNav's
# inflection weighting) | stop_oversample (STOP steps drawn stop_weight times as often)
sampling: uniform
stop_weight: 10.0
# the held-out learning curve: every heldout_every iterations (0: never), score heldout_pairs
# steps (null: all) of the VAL homes' demonstrations teacher-forced (navllm/training/heldout.py)
heldout_every: 2000
heldout_pairs: 1000
