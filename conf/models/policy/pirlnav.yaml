# @package policy
# PIRLNav's IL policy (navllm/models/il_policy.py; PolicyConfig there is the schema).
# Defaults are the paper's (ResNet-50 with base planes 32 and 16 GroupNorm groups, visual
# features 512, 32-d embeddings, 2-layer GRU 2048); conf/profile/*.yaml shrink it.
defaults:
  - policy_schema
  - _self_

name: pirlnav
image_size: ${sim.image_size}   # [H, W] of the rgb frames the policy sees
n_actions: 6
n_categories: 6
embed_size: 32                  # gps, compass [cos, sin], objectgoal, previous action
hidden_size: 2048               # GRU width
num_layers: 2                   # GRU layers
visual:
  backbone: resnet50            # resnet10 | resnet18 | resnet34 | resnet50 | resnet101 (GroupNorm)
  layers: null                  # blocks per stage, e.g. [1, 1, 1]; null = the backbone's own
  base_planes: 32
  groups: 16                    # GroupNorm groups; must divide base_planes
  stem_kernel: 7
  stem_stride: 2
  stem_pool: true               # 3x3 stride-2 max pool after the stem
  downsample: 1                 # average-pool frames by this factor before the ResNet
  compression_flat_size: 2048   # 3x3 compression conv keeps about this many numbers
  output_size: 512              # visual feature size
  normalize_inputs: true        # RunningMeanAndVar input normalisation
augment:                        # training only (colour jitter + random shift, PIRLNav "jitter+shift")
  enabled: true
  brightness: 0.4
  contrast: 0.4
  saturation: 0.4
  hue: 0.0                      # PIRLNav uses 0.4; our goal categories are told apart by colour
  shift_fraction: 0.0625        # up to 1/16 of the image side (PIRLNav: 16 px of 256)
# Coarse views of other sensors beside the RGB frame (PIRLNav: none; see il_policy.py):
# goal_mask (per cell, the fraction of pixels the semantic sensor labels as the goal) and depth
# (per cell, the mean depth), on an extra_grid x extra_grid layout of the frame.
extra_inputs: []
extra_grid: 8
