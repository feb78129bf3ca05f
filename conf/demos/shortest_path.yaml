# PIRLNav's shortest-path demonstrations: the oracle geodesic follower (NavGrid's field) to
# the nearest view point of the goal category; knows the home, no exploration, no imperfection.
# The schema, ShortestPathDemosConfig (navllm/demos/config.py), gives these values' types; the demonstrators
# check their ranges.
defaults:
  - shortest_path_schema
  - _self_

source: shortest_path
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
imperfection:
  extra_look_around_prob: 0.0
  extra_look_around_turns: [2, 4]
  hesitation_prob: 0.0
  look_pair_prob: 0.0
  detour_prob: 0.0
