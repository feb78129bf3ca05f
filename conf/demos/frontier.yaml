# PIRLNav's frontier-exploration demonstrations: the same map-keeping explorer as human_like,
# nearest frontier first until the goal is seen, no initial spin and no imperfection.
# The schema, FrontierDemosConfig (navllm/demos/config.py), gives these values' types; the demonstrators
# check their ranges.
defaults:
  - frontier_schema
  - _self_

source: frontier
seed: 0
splits: [train]
num_workers: 1
drop_failures: true
initial_spin_turns: 0
turn_threshold_deg: 15.0
waypoint_lookahead: 0.75
frontier_min_cells: 4
frontier_min_distance: 0.3
frontier_reached_distance: 0.3
frontier_choice: nearest
promising_size_weight: 0.0
promising_heading_weight: 0.0
goal_margin: 0.15
replan_every: 4
recovery_spin_turns: 11     # look around once more (twice at most) when nothing is left to explore
imperfection:
  extra_look_around_prob: 0.0
  extra_look_around_turns: [2, 4]
  hesitation_prob: 0.0
  look_pair_prob: 0.0
  detour_prob: 0.0
