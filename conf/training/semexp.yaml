# @package training.semexp
# PPO for SemExp's global (long-term-goal) policy (navllm/training/semexp.py; SemExpTrainConfig
# there is the schema). One action = one long-term goal; reward: geodesic progress over the steps
# it drives + a success bonus (SemExp's ObjectNav reward). The budget is set per profile.
defaults:
  - semexp_schema
  - _self_

updates: 40                 # PPO updates
episodes_per_update: 4      # whole train episodes per update
max_steps: 300              # env steps per training episode
epochs: 4
minibatches: 2
lr: 2.5e-4                  # Adam (SemExp 2.5e-5 over 10M frames; our budgets are ~10^3x shorter)
gamma: 0.99                 # per long-term-goal choice
gae_lambda: 0.95
clip: 0.2
entropy_coef: 0.01
value_coef: 0.5
max_grad_norm: 0.5
distance_reward: 1.0        # per metre of geodesic progress (ground truth scores training only)
success_reward: 2.5
slack_reward: 0.001         # per env step
checkpoint_every: 10
