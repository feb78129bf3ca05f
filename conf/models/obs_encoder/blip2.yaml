# @package obs_encoder
# A real BLIP-2's ViT + query tokens + Q-Former (the paper), from a local checkpoint:
# models/obs_encoder=blip2 obs_encoder.path=/models/blip2-opt-2.7b  (loaded with
# Blip2Model.from_pretrained; its language model is dropped). Frozen during fine-tuning.
# The schema, Blip2EncoderConfig (navllm/models/obs_encoder.py), gives these values' types and ranges.
defaults:
  - blip2_schema
  - _self_

name: blip2
path: null                 # required: obs_encoder.path=DIR
