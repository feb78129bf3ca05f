# @package _global_
# SemExp: the modular baseline (Table 1): depth + semantic map, long-term goal policy, local
# planner. The simulator's semantic image stands in for Mask R-CNN (see conf/models/semexp/default.yaml).
variant:
  name: semexp
  kind: semexp
