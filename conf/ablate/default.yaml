# The whole ablation (navllm/ablate.py): every variant and baseline and a mixing-weight sweep,
# each a `python -m navllm.run` process, `jobs` at a time; then the report. Every stage is
# cached (and locked while it is computed), so parallel jobs never compute a stage twice and a
# second ablation recomputes nothing.
#
# Jobs start in this order as workers free up: first the ones whose stages the others reuse
# (il: homes, demonstrations, the collector; no_ft: the LLM and the observation encoder, while
# il trains), the short baselines that need no IL, full (the fine-tuning examples), the sweep
# after full (its w = 0.8 trial is full's stages). A job is a variant with optional overrides
# ("il eval.mode=argmax": the extra evaluation-mode rows), `sweep:NAME` (a sweep in sweeps/: its
# trials evaluate on val) or `best:NAME` (waits for that sweep, evaluates its best point on test).
# The schema, AblateConfig (navllm/config.py), gives these values' types.
defaults:
  - ablate_schema
  - _self_

jobs_order: [il, no_ft, rl, semexp, full, direct_action, "sweep:mixing_weight", no_collision_check,
             consecutive_obs, rl_ft, "il eval.mode=argmax", "full eval.mode=sampled", "best:mixing_weight"]
# Training seeds: every job but the sweep runs once per seed (`seed=S`: every trained stage and the
# eval's sampling); the report aggregates over seeds. Episodes do not depend on it (sim.episodes_seed).
seeds: [0]
# Rounds of test homes: round k evaluates every row on the first round_homes[k] test homes (the
# rows' training comes first), then the report is rebuilt on those episodes ("interim: ..."); a
# last round evaluates the rest. Each round reuses the earlier rounds' episodes (an episode's
# result does not depend on the others), so the final report's numbers are those of one round.
# The sweep's trials are spread over the rounds but the last. [] = one round.
round_homes: [2, 6, 12]
jobs: 2                  # jobs at once; the laptop has 2 cores (each job then gets threads // jobs)
sweep_trials: 6          # the study's total trials: the grid's six weights (relaunching adds none once reached)
log_dir: ablate_logs/${profile.name}   # one <job>.log each; relative to the launch directory
report: true
dry_run: false          # true: check every job's config and print its command; run nothing
reuse_check: true       # a job whose stages are all cached is done in-process, not launched (~10 s each)
