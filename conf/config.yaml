# Hydra root config. Components are config groups mirroring navllm/<subpackage>
# (conf/models/llm configures navllm/models/llm.py); each file's `# @package` line names the
# key it fills (cfg.llm), and each merges its schema (types and ranges) first (navllm/config.py).
# A profile (tiny | small | paper) sizes them all; +variant=NAME picks the method.
defaults:
  - sim: default
  - demos: human_like
  - models/policy: pirlnav            # cfg.policy: the IL policy, also the NavLLM history collector
  - models/navllm: default            # cfg.model: NavLLM (history, output, targets)
  - models/llm: tiny                  # cfg.llm: its LLM backbone (models/llm=hf llm.path=DIR)
  - models/obs_encoder: sim_pretrained  # cfg.obs_encoder: its observation encoder
  - models/prompt: default            # cfg.prompt: its text prompt
  - models/semexp: default            # cfg.semexp: the SemExp baseline's map, goals and planner
  - models/segmenter: default         # cfg.segmenter: what SemExp and the goal_mask input see
  - training: [il, finetune, align, ppo, rl_ft, semexp, segmenter]  # cfg.training.<name>
  - eval: default
  - tracking: default
  - report: default
  - ablate: default
  - profile: small
  - _self_

# Set by +variant=NAME (conf/variant/*.yaml); run.py refuses to start without it.
variant: null

seed: 0
# Content-addressed stage cache; relative paths are resolved against the launch directory.
cache_dir: .navllm_cache
# Torch intra-op threads for training and evaluation. 1: on the 2-core laptop the second core
# serves the simulator workers and the ablation's second job (a second torch thread buys only
# ~1.3x in training and slows small-op decoding down). Results can differ in the last digits
# between thread counts, and stage keys do not include it: keep one value per cache.
threads: 1
# The device of every stage that computes (IL, PPO / DD-PPO, RL-FT, the observation encoder,
# the LLM's fine-tuning, every evaluated agent): auto (CUDA when present, else the CPU) | cpu |
# cuda | cuda:N (navllm/devices.py). Like `threads`, stage keys do not include it: a stage
# computed on one device is reused on the other (results differ in the last digits; README).
device: auto
# Worker processes for CPU-parallel work (replaying demonstrations).
workers: 2

hydra:
  job:
    chdir: false
  run:
    dir: outputs/${now:%Y-%m-%d}/${now:%H-%M-%S}
  sweep:
    dir: multirun/${now:%Y-%m-%d}/${now:%H-%M-%S}
    subdir: ${hydra.job.num}
