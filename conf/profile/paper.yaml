# @package _global_
defaults:
  # The paper's backbones from local checkpoints: set llm.path=/models/llama-13b and
  # obs_encoder.path=/models/blip2 (both are required; a missing one is a clear error).
  - override /models/llm: hf
  - override /models/obs_encoder: blip2
# The paper's scale (80 train / 20 test scenes, 2k test episodes, ResNet-50, GRU 2048,
# LLaMA-13B + BLIP-2 from local paths, 80k iterations of batch 6). For a GPU cluster.
profile:
  name: paper
sim:
  image_size: [480, 640]
  home:
    rooms: [4, 7]
  splits:
    train: {scenes: 80, episodes: 77000}
    val: {scenes: 10, episodes: 500}     # tuning homes of our own (HM3D has no third split)
    test: {scenes: 20, episodes: 2000}   # HM3D val's size: the paper's evaluation set
policy:                       # PIRLNav: ResNet-50 (32 base planes, 16 groups), GRU 2048
  visual: {downsample: 2}     # 480x640 frames average-pooled to 240x320, as habitat-baselines
training:
  finetune: {episodes: 9600, iterations: 80000, batch_size: 6}
  il: {updates: 40000, batch_episodes: 32}  # PIRLNav: 20k updates x 2 mini-batches of 32 envs x 64 steps
  ppo: {updates: 100000, num_workers: 8, envs_per_worker: 4}   # DD-PPO: ~200M frames (64 x 4 x 8 per update)
  rl_ft: {updates: 150000, num_workers: 8, envs_per_worker: 4}  # PIRLNav RL-FT: ~300M frames; 50 critic-only updates
  semexp: {updates: 1250, episodes_per_update: 16, max_steps: 500}   # ~10M frames, SemExp's budget
semexp:
  map_size_m: 64.0            # homes of up to 7 rooms: the map must hold twice their extent
