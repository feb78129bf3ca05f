# @package training.align
# MiniGPT-4's first stage (navllm/training/align.py; AlignConfig there is the schema): the
# observation projection learns to caption train-home frames with the LLM frozen. NavLLM's
# obs_proj starts from it (no_ft zero-shot, every fine-tuned variant). Profiles shrink it.
defaults:
  - align_schema
  - _self_

episodes: 400         # train demonstrations whose frames are captioned
frame_stride: 2       # every n-th frame
min_share: 0.02       # a category is named when it covers this share of the frame
steps: 2000           # AdamW steps on the projection
batch_size: 32
lr: 1.0e-3            # linear warm-up, then linear decay to 0
warmup: 50
checkpoint_every: 500 # resumable checkpoints in the stage workdir
log_every: 50
seed: ${seed}
