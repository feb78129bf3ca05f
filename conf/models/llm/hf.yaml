# @package llm
# Any local causal-LM checkpoint (a directory written by save_pretrained: config.json,
# weights, tokenizer files), loaded with AutoModelForCausalLM / AutoTokenizer.from_pretrained.
# The paper profile points it at LLaMA-13B: models/llm=hf llm.path=/models/llama-13b
# The schema, HFLLMConfig (navllm/models/llm.py), gives these values' types and ranges.
defaults:
  - hf_schema
  - _self_

name: hf
path: null                 # required: llm.path=DIR (a missing path is an error naming llm.path)
trainable: projections     # projections (the paper: LLM frozen) | lora | all
dtype: bfloat16            # float32 on CPU
autocast: true             # bf16 autocast of the LLM on CUDA (navllm.devices.autocast); no effect on the CPU
lora:
  r: 16
  alpha: 32.0
  dropout: 0.05
  targets: [q_proj, v_proj]
