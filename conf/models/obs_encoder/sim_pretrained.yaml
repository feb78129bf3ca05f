# @package obs_encoder
# The embedded default observation encoder: a small ViT (Blip2VisionModel) + Q-Former
# (Blip2QFormerModel, 32 queries) pretrained on simulator frames by the obs_encoder stage
# (navllm.models.obs_encoder.pretrain_obs_encoder), supervised by the semantic image (which
# categories are in view, and where on a grid x grid map) and depth (mean per grid cell).
# Frozen during fine-tuning.
# The schema, SimEncoderConfig (navllm/models/obs_encoder.py), gives these values' types and ranges.
defaults:
  - sim_pretrained_schema
  - _self_

name: sim_pretrained
path: null                 # null: the obs_encoder stage's output; or a directory from save_obs_encoder
image_size: 64             # frames are resized to this square before patching
patch_size: 8
num_query_tokens: 32
vision:
  hidden_size: 128
  intermediate_size: 256
  num_layers: 3
  num_heads: 4
qformer:
  hidden_size: 128
  intermediate_size: 256
  num_layers: 2
  num_heads: 4
  cross_attention_frequency: 1
pretrain:
  episodes: 200            # demonstrations whose frames pretrain the encoder
  seed: 0
  steps: 1500
  batch_size: 32
  lr: 3.0e-4
  weight_decay: 0.01
  grid: 4                  # coarse grid for "where" (category presence) and "how far" (depth)
  depth_weight: 1.0
  val_fraction: 0.1
  checkpoint_every: 200    # steps between resumable checkpoints in the stage workdir
  log_every: 50
