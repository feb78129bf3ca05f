# @package llm
# The embedded default LLM: a small Llama-architecture model + byte-level BPE tokenizer that
# the project builds itself (navllm.models.llm.build_tiny_llm), saved with save_pretrained and
# loaded back with AutoModelForCausalLM / AutoTokenizer.from_pretrained like any checkpoint.
# The schema, TinyLLMConfig (navllm/models/llm.py), gives these values' types and ranges.
defaults:
  - tiny_schema
  - _self_

name: tiny
path: null                 # null: built once into <cache_dir>/llm_tiny/<hash of the keys below>
trainable: projections     # projections (the paper: LLM frozen) | lora | all
dtype: float32
autocast: true             # bf16 autocast of the LLM on CUDA (navllm.devices.autocast); no effect on the CPU
seed: 0
vocab_size: 512            # BPE trained on the prompt/answer corpus; digits are single tokens
hidden_size: 128
intermediate_size: 256
num_layers: 2
num_heads: 4
max_position_embeddings: 512
corpus_size: 2000          # text-only (prompt, answer) pairs for the tokenizer and pretraining
pretrain:                  # short LM "pretraining" on the corpus (0 steps: random init)
  steps: 300
  batch_size: 16
  lr: 3.0e-3
lora:                      # used when trainable=lora
  r: 8
  alpha: 16.0
  dropout: 0.0
  targets: [q_proj, v_proj]
