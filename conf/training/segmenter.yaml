# @package training.segmenter
# Training the segmenter (navllm/training/segmenter.py; SegmenterTrainConfig there is the schema)
# on the replayed frames of the first `episodes` train demos; scored on val-home frames.
defaults:
  - segmenter_schema
  - _self_

episodes: 64              # train demos whose replayed frames are the training set
steps: 1500               # AdamW steps, learning rate cosine-decayed to 0
batch_size: 32            # frames per step, drawn from (seed, step) alone
lr: 3.0e-3
weight_decay: 1.0e-4
class_weighting: true     # 1 / sqrt(pixel frequency): goal pixels are a few percent of a frame
flip: true                # mirror half of each batch left-right
val_views: 12             # headings per val episode start (12 x 30 deg: a full turn)
checkpoint_every: 500     # steps between resumable checkpoints
log_every: 50
seed: ${seed}
