# @package _global_
# The embedded default: the whole ablation on a 2-core laptop in hours, its first interim report
# in 50-80 min (docs/PERFORMANCE.md has the figures).
profile:
  name: small
sim:
  image_size: [64, 64]
  home:
    rooms: [3, 4]
  splits:
    train: {scenes: 16, episodes: 400}
    val: {scenes: 6, episodes: 60}       # tuning: the sweep's objective
    test: {scenes: 20, episodes: 200}    # every table and finding
policy:                       # PIRLNav IL policy, shrunk for 64x64 frames and 2 CPU cores
  hidden_size: 512
  visual: {backbone: resnet10, base_planes: 16, groups: 8, stem_kernel: 3,
           compression_flat_size: 512, output_size: 256}
  # coarse goal-pixel and depth grids beside the frame: a few hundred demos cannot teach a
  # from-scratch ResNet which pixels are the goal (see il_policy.py); paper keeps PIRLNav's RGB only
  extra_inputs: [goal_mask, depth]
segmenter: {channels: [8, 16, 32]}   # [16, 32, 64] costs ~3x per step at 64x64
training:
  segmenter: {steps: 1000, batch_size: 16}  # a few minutes on 2 cores
  # lr chosen on val (README, "what stands in for what"): at 3e-3 direct_action learnt only its answers' marginal
  # every train demo (27,273 pairs), 2 epochs of them (9,092 iterations of 6) at lr 3e-4, uniform
  # draws: the best of 9 points of +sweep=finetune_budget on val (docs/RESULTS.md)
  finetune: {episodes: null, epochs: 2.0, iterations: null, batch_size: 6, lr: 3.0e-4, warmup: 50,
             checkpoint_every: 500, heldout_every: 500, heldout_pairs: 480}
  align: {episodes: 60, steps: 300, batch_size: 16, warmup: 20, checkpoint_every: 100, log_every: 20}
  il: {updates: 900, batch_episodes: 8}      # val success 0.775 sampled (40 episodes)
  # RL budgets (frames = updates x rollout_steps x envs_per_worker x num_workers), sized to
  # about 10 min of 2 cores each; the paper's DD-PPO trained on billions (README)
  ppo: {updates: 80, num_workers: 2, envs_per_worker: 2, rollout_steps: 64}      # 20,480 frames
  rl_ft: {updates: 48, num_workers: 2, envs_per_worker: 2, rollout_steps: 64,    # 12,288 frames
          actor_frozen_updates: 12, actor_warmup_updates: 12}                   # critic-only, warm-up, decay
  semexp: {updates: 30, episodes_per_update: 4, max_steps: 300}   # SemExp's global policy
llm:
  # The tiny backbone has no language pretraining worth the name (300 LM steps on the
  # prompt corpus): frozen, it cannot learn to write the answer from soft tokens (every
  # answer parsed as all zeros, so the collector's fallback acted). So tiny/small train it
  # all; the paper profile keeps the paper's regime (projections only, LLaMA frozen).
  trainable: all
obs_encoder:
  pretrain: {episodes: 120, steps: 600}
ablate:
  sweep_trials: 6
