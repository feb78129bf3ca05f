# @package _global_
# CI and tests: every stage runs in minutes on 2 cores.
profile:
  name: tiny
# Replay in the calling process: the suite and the tiny ablation keep both cores busy with two
# processes, where two spawned workers' imports (~5 s each) cost more than they save (tiny's 128
# demos: 6-7 CPU-s in process against ~10 in two workers). The frames are the same.
workers: 1
sim:
  image_size: [32, 32]
  # Episodes end at 300 steps, not Habitat's 500 (small and paper keep 500): tiny homes are 2-3
  # rooms of at most 3.5 m, start-to-goal geodesics <= 7 m. In the tiny ablation at 4886ac3 the
  # longest demonstration took 245 steps and no evaluated episode succeeded after step 224, while
  # every NavLLM variant never stopped and played all 500 steps: most of that ablation's time.
  max_steps: 300
  home:
    rooms: [2, 3]
    room_size: [3.0, 3.5]
    distractors_per_room: [0, 1]
  splits:
    train: {scenes: 16, episodes: 128}   # enough homes for IL to generalise to val
    val: {scenes: 2, episodes: 8}
    test: {scenes: 2, episodes: 8}
policy:                       # PIRLNav IL policy, shrunk for 32x32 frames and 2 CPU cores
  hidden_size: 256
  visual: {backbone: resnet10, layers: [1, 1, 1], base_planes: 16, groups: 8, stem_kernel: 3,
           stem_pool: false, compression_flat_size: 256, output_size: 128}
  # coarse goal-pixel and depth grids beside the frame: a few hundred demos cannot teach a
  # from-scratch ResNet which pixels are the goal (see il_policy.py); paper keeps PIRLNav's RGB only
  extra_inputs: [goal_mask, depth]
segmenter: {channels: [8, 16, 32]}   # 32x32 frames: two poolings are enough
training:
  segmenter: {episodes: 24, steps: 300, batch_size: 16, checkpoint_every: 100}
  # CI's stand-in: one epoch over the first 8 train demos (~60 iterations); every demo's
  # features would add ~1 min to the tiny store that most tests build
  finetune: {episodes: 8, epochs: 1.0, iterations: null, batch_size: 6, lr: 3.0e-3, warmup: 15,
             checkpoint_every: 30, log_every: 10, heldout_every: 60, heldout_pairs: 48}
  align: {episodes: 8, frame_stride: 3, steps: 40, batch_size: 16, warmup: 5, checkpoint_every: 20, log_every: 10}
  il: {updates: 200, batch_episodes: 8}   # ~1.5 min: the tests' store and the tiny ablation wait on it
  ppo: {updates: 3, num_workers: 2, envs_per_worker: 1, rollout_steps: 16, checkpoint_every: 2}
  rl_ft: {updates: 3, num_workers: 1, envs_per_worker: 2, rollout_steps: 16, checkpoint_every: 2,
          actor_frozen_updates: 1, actor_warmup_updates: 1}
  semexp: {updates: 2, episodes_per_update: 2, max_steps: 60, checkpoint_every: 1}
llm:
  # The tiny backbone has no language pretraining worth the name (300 LM steps on the
  # prompt corpus): frozen, it cannot learn to write the answer from soft tokens (every
  # answer parsed as all zeros, so the collector's fallback acted). So tiny/small train it
  # all; the paper profile keeps the paper's regime (projections only, LLaMA frozen).
  trainable: all
obs_encoder:
  pretrain: {episodes: 16, steps: 60, checkpoint_every: 30, log_every: 10}
ablate:
  sweep_trials: 3
  round_homes: []        # two test homes: a round of one would add a launch per row and a report
