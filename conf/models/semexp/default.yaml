# @package semexp
# SemExp, the modular baseline (navllm/models/semexp.py; SemExpConfig there is the schema).
# Long-term goals: SemExp's global policy, learned with PPO over the map (navllm/models/semexp_goal.py,
# the train_semexp stage, conf/training/semexp.yaml); `goal_policy: frontier` is a rule instead.
# The local planner is deterministic.
# Perception: the segmenter's labels (conf/models/segmenter, trained on train homes) stand in for
# SemExp's Mask R-CNN (one map channel per goal category) at evaluation; the sensor is never read there.
defaults:
  - semexp_schema
  - _self_

goal_policy: learned        # learned (SemExp's global policy, PPO: the train_semexp stage) | frontier
frontier: nearest           # frontier option: nearest (geodesic) | largest cluster
goal_interval: 25           # steps between long-term goal choices (SemExp: 25)
map_cell_size: 0.05         # m (SemExp: 5 cm)
map_size_m: 40.0            # square map centred on the episode start (twice the largest home extent)
obstacle_min_height: 0.15   # m: lower depth points are floor
obstacle_max_height: 1.5    # m: higher points (ceiling) are ignored
explore_range_m: 3.0        # free-space rays are trusted up to this range
inflate_m: 0.0              # obstacle inflation beyond sim.agent_radius
inflations:                 # tried in turn when no goal is reachable: map noise or a collision mark
  - {scale: 1.0, collisions: true}   # can close a doorway at full inflation (SemExp does the same);
  - {scale: 0.6, collisions: true}   # scale: of the inflation radius, collisions: block collision marks
stop_distance: 0.8          # m from the goal's map cells (around obstacles) to call stop; < sim.view_point_radius
goal_min_frames: 16         # frames that must label a cell as the goal before it counts (Mask R-CNN's score threshold); chosen on val
turn_threshold_deg: 15.0    # turn if the waypoint is off by more, else move forward
lookahead_m: 0.5            # waypoint distance along the planned path
min_frontier_cells: 4
frontier_reached_m: 0.5
initial_spin: true          # a 360 deg look-around at the start of each episode
plan_margin_m: 1.0          # planning window = known part of the map + this margin
goal_net:                   # the learned global policy (goal_policy: learned)
  crop_m: 10.0              # side of the agent-centred map crop it sees
  grid: 5                   # it picks one of grid x grid blocks of the crop (2 m each)
  pool: 5                   # map cells max-pooled into one input pixel
  channels: 32
