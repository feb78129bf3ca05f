# @package training.ppo
# DD-PPO from scratch, the `rl` baseline (navllm/training/ppo.py; PPOConfig there is the schema).
# Defaults are habitat-baselines' DD-PPO ObjectNav PPO settings; conf/profile/*.yaml set the budget.
defaults:
  - ppo_schema
  - _self_

updates: 2000               # PPO updates; each = rollout_steps x envs_per_worker x num_workers frames
num_workers: 2              # DD-PPO processes (torch.distributed gloo); 1 = single process
envs_per_worker: 2          # ObjectNavEnvs stepped by each worker (own episode shard and seed)
rollout_steps: 64
epochs: 4
num_minibatches: 2          # env sequences per minibatch = envs_per_worker / num_minibatches
clip: 0.2
value_coef: 0.5
entropy_coef: 0.01
max_grad_norm: 0.2
lr: 2.5e-4                  # Adam
eps: 1.0e-5
linear_lr_decay: false
gamma: 0.99
gae_lambda: 0.95
normalize_advantage: true
clip_value_loss: true
update_obs_norm: true       # RunningMeanAndVar statistics from the rollouts (averaged over workers)
checkpoint_every: 10        # updates between resumable checkpoints in the stage workdir
log_every: 1                # updates between MLflow points (train/episode_return, train/success, ...)
stats_window: 50            # finished episodes averaged in the logged episode statistics
seed: ${seed}
reward:                     # Habitat's ObjectNav reward (navllm/training/rewards.py)
  kind: habitat             # habitat: success bonus + DistanceToGoal reduction + slack | success
  success_reward: 2.5
  slack_reward: -0.01
  distance_coef: 1.0
  charge_skipped_slack: true  # a failed stop pays the slack of the steps it skipped (rewards.py: why)
