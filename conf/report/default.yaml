# Reports built from the MLflow store alone (navllm/report): `python -m navllm.report profile=...`.
# Relative paths are resolved against the launch directory.
# The schema, ReportConfig (navllm/config.py), gives these values' types and ranges.
defaults:
  - report_schema
  - _self_

dir: reports/${profile.name}
# Hierarchical bootstrap (homes, then episodes within a home, then training seeds; paired
# differences share the home/episode draws): navllm/report/stats.py.
bootstrap_resamples: 10000
bootstrap_seed: 0
confidence: 0.95
# Which `full` eval run is "Ours": the one at this mixing weight. null = the weight the
# full variant's composed config gives (model.mix_weight / variant.mix_weight / ...).
default_mix_weight: null
# The eval identity a run must have to be a row (split test) or a sweep point (split val).
# null = the profile's default: `eval.episodes` / `eval.max_steps` of the composed
# `+variant=full profile=<profile> eval.split=<split>`. Set them to report a non-default eval.
identity:
  episodes: null
  max_steps: null
  val_episodes: null
  val_max_steps: null
# The test world key (tag navllm.eval.world) the rows must share. null = the one all matching
# runs have (runs on several worlds stop the report with their ids); set it to pick one.
world: null
# Only the runs the composed config makes: a row's eval run must have the eval stage key that
# `+variant=<variant>` with the launch's overrides gives (a run trained under another budget,
# say, is left out and named in the notes). false: every run of the eval identity, the latest
# per seed.
composed_runs_only: true
# Also record the report as an MLflow run (tag navllm.stage=report) with the files as artifacts.
log_to_mlflow: true
