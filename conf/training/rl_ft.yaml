# @package training.rl_ft
# PIRLNav's RL fine-tuning of the IL checkpoint, the `rl_ft` baseline (navllm/training/rl_ft.py;
# RLFtConfig there is the schema): PPO's settings (ppo.yaml, the same update code as `rl`) with
# the differences below. The visual encoder and the input embeddings are frozen, the critic is
# re-initialised; conf/profile/*.yaml set the budget. PPO's `lr` is unused here: the actor and
# critic schedules below set the param groups' rates.
defaults:
  - ppo@_here_                # ppo.yaml's keys and values, here at training.rl_ft
  - rl_ft_schema              # typed as RLFtConfig: adds the keys below (navllm/config.py)
  - _self_

num_workers: 1              # DD-PPO processes (gloo)
update_obs_norm: false      # the encoder and its input statistics stay frozen
critic_lr: 2.5e-4           # critic head: ramps 0 -> critic_lr over critic_warmup_updates
critic_warmup_updates: 0
actor_lr: 1.5e-5            # actor head + GRU: frozen for actor_frozen_updates (critic-only phase),
actor_frozen_updates: 50    # then ramps 0 -> actor_lr over actor_warmup_updates
actor_warmup_updates: 50
linear_lr_decay: true       # after its warm-up each rate decays linearly to 0 at `updates` (PIRLNav)
reward:                     # sparse success reward (PIRLNav)
  kind: success
  success_reward: 2.5
  slack_reward: 0.0
  distance_coef: 0.0
  charge_skipped_slack: true  # no effect without slack
