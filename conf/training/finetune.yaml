# @package training.finetune
# NavLLM fine-tuning (navllm/training/finetune.py; FinetuneConfig there is the schema).
# Defaults are the paper's budget: 80k iterations of 6 observation-action pairs, which
# touches 4.8k-9.6k demonstrations; profiles shrink it.
defaults:
  - finetune_schema
  - _self_

episodes: 9600        # demonstrations whose steps form the training set (features computed once)
iterations: 80000
batch_size: 6
lr: 1.0e-4            # AdamW; linear warm-up, then linear decay to 0
warmup: 100
weight_decay: 0.0
max_grad_norm: 1.0
checkpoint_every: 500 # resumable checkpoints in the stage workdir
log_every: 50
seed: ${seed}
sampling: uniform     # uniform (the paper: every pair alike) | inflection (PIRLNav's inflection weighting)
