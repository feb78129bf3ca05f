# Evaluation (navllm/eval). `navllm.run` evaluates on `test`; a sweep trial on `val` (its sweep
# file sets eval.split), so defaults are chosen on val and every table reads test.
# The schema, EvalConfig (navllm/eval/config.py), gives these values' types and ranges.
defaults:
  - eval_schema
  - _self_

split: test
episodes: ${sim.splits.${eval.split}.episodes}
num_envs: 8                 # envs on the vector env (several per process); results do not depend on it
block_size: 10              # episodes per block: intermediate success is reported per block
# How the agent turns its output into an action: `default` is each method's own paper's practice:
# IL / RL / RL_Ft sample (habitat-baselines' evaluation, PIRLNav's: argmax traps a BC policy in
# turn-bump loops), NavLLM variants take the most likely action (the paper), SemExp plans
# deterministically. `sampled` / `argmax` force one mode (NavLLM samples from its decoded
# distribution); samples are drawn from each episode's own generator, seeded by (seed, episode).
mode: default
max_steps: ${sim.max_steps}  # episode step limit (500, as Habitat); tests lower it to stay fast
