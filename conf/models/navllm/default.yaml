# @package model
# NavLLM (navllm/models/navllm_model.py), at cfg.model. Variants override history / output /
# collision_check; the trainer reads mix_weight and collision_check for the targets.
# The schema, NavLLMConfig (navllm/models/navllm_model.py), gives these values' types and ranges.
defaults:
  - model_schema
  - _self_

name: navllm
history: collector         # collector (IL policy GRU features) | consecutive_obs | none (no_ft)
output: distribution       # distribution (the paper's sentence) | action (direct_action)
decode: constrained        # constrained (template + greedy digits / exact phrase scoring; the greedy reading)
                           # | expected (each number's expected value under the digit distributions)
                           # | generate (transformers' generate + the parser)
mix_weight: 0.8            # P = renorm(zero_colliding(w * P_SOTA + (1 - w) * P_gt)), w in [0, 1]
collision_check: true      # false: the no_collision_check variant
direct_target: demo        # output=action learns: demo (the demonstrated action after the collision
                           # check, the paper) | mix_argmax (the argmax of the mixed target P)
finetune: true             # false: the no_ft variant (the backbone zero-shot)
num_query_tokens: 32       # history / observation tokens
window: 15                 # consecutive_obs: observations per window
consecutive_tokens_per_frame: 4  # consecutive_obs: tokens per past frame (pooled from its 32 queries)
seed: 0                    # projection init and the training paraphrase RNG
history_qformer:           # Q-Former projecting history features to 32 tokens
  hidden_size: 128
  num_layers: 2
  num_heads: 4
  intermediate_size: 256
