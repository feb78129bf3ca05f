# The procedural pybullet world (navllm/sim). Profiles override sizes and counts.
# SimConfig (navllm/sim/config.py) is the schema: the types and ranges of these values.
defaults:
  - sim_schema
  - _self_

image_size: [64, 64]        # [height, width] of rgb / depth / semantic
hfov_deg: 79.0
sensor_height: 0.88
agent_radius: 0.18
forward_step: 0.25
turn_deg: 30.0
tilt_deg: 30.0
depth_min: 0.5
depth_max: 5.0
max_steps: 500
success_distance: 0.1
view_point_radius: 1.0
cell_size: 0.05             # navigation grid resolution (m)
episode_sampling:
  min_geodesic: 1.5         # m: starts at least this far (geodesic) from the goal's view points
  out_of_view_fraction: 0.8 # share of episodes whose start has no line of sight to any goal instance
  max_tries: 200            # start cells tried per episode before relaxing the constraints
home:
  rooms: [3, 4]             # inclusive range of rooms per home
  room_size: [3.0, 4.5]     # range of room side lengths (m)
  wall_height: 2.5
  wall_thickness: 0.1
  door_width: 1.0
  distractors_per_room: [1, 3]
# Which episodes each split's homes hold: a pure function of (split, home seed, episodes_seed).
# Kept apart from the training `seed`, so that every training seed meets the same episodes and
# two runs pair on (world key, episode id).
episodes_seed: 0
# Three splits, homes disjoint by seed: train (learning), val (tuning: sweeps and every choice of
# a default), test (every table, figure and finding). Each split's world is its own stage.
splits:
  train:
    scenes: 16
    seed_offset: 0          # train homes use seeds seed_offset .. seed_offset+scenes-1
    episodes: 400
  val:
    scenes: 6
    seed_offset: 100000     # disjoint from train by construction
    episodes: 60
  test:
    scenes: 20
    seed_offset: 200000     # disjoint from train and val
    episodes: 200
