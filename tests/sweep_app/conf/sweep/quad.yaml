# @package _global_
# A sweep definition for the test app, written like the ones in sweeps/.
defaults:
  - override /hydra/sweeper: navllm_optuna

hydra:
  sweeper:
    study_name: quad
    config_check: null        # the test app is not navllm: no navllm config check
    not_in_trial_config: [tracking, sleep, child_runs]   # the app's keys no result depends on
    direction: maximize
    objective: success
    n_trials: 3
    sampler:
      name: random
      seed: 0
    pruner:
      name: none
    params:
      x: float(0.0, 1.0)
      arch: choice(a, b)
