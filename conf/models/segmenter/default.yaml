# @package segmenter
# The segmenter (navllm/models/segmenter.py; SegmenterConfig there is the schema): a tiny U-Net
# from RGB + depth to 8 classes (background, the 6 goals, other furniture), trained on train-home
# frames with the semantic sensor's labels; it stands in for SemExp's Mask R-CNN, and SemExp's map
# and the IL policy's goal_mask read it at training and evaluation alike.
defaults:
  - segmenter_schema
  - _self_

channels: [16, 32, 64]   # features per U-Net level (2x2 max pooling between levels)
groups: 4                # GroupNorm groups; must divide every width
use_depth: true          # depth as a 4th input channel beside RGB
predict_batch: 256       # frames per forward when predicting (memory only)
