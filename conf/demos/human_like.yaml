# Scripted stand-in for the paper's 77k human demonstrations (navllm.demos): does not know
# the home, spins first, maps what it sees, explores the most promising frontier, heads for
# the goal once seen and stops inside the view-point region; seeded human-like imperfection.
# The schema, HumanLikeDemosConfig (navllm/demos/config.py), gives these values' types; the demonstrators
# check their ranges.
defaults:
  - human_like_schema
  - _self_

source: human_like
seed: 0
splits: [train]             # which episode splits get demonstrations
num_workers: 1              # processes for generation and replay (2-core laptop: 1 or 2)
drop_failures: true         # drop unsuccessful demos (they are counted in the stats)
initial_spin_turns: 11      # 11 x 30 deg shows all 360 deg with the 79 deg HFOV
turn_threshold_deg: 15.0    # turn toward the waypoint when off by more than this
waypoint_lookahead: 0.75    # metres along the planned path to aim at
frontier_min_cells: 4       # smaller frontier pieces are ray-casting slivers
frontier_min_distance: 0.3  # metres; ignore frontier cells this close
frontier_reached_distance: 0.3
frontier_choice: promising  # nearest | promising (size and heading matter too)
promising_size_weight: 0.5
promising_heading_weight: 0.3
goal_margin: 0.35           # aim (and with stop_inside, stop) this far inside the view-point region
stop_inside: true           # stop goal_margin inside it, not on entering the success zone: a learner
                            # that stops a step early still succeeds (see README, "What stands in")
settle_steps: 6             # stop_inside: stop where it stands after this many steps in the zone
replan_every: 4             # steps between routine replans (also replans on events)
recovery_spin_turns: 11     # look around once more (twice at most) when nothing is left to explore
imperfection:
  extra_look_around_prob: 0.03    # per step while exploring: turn 2-4 steps to look around
  extra_look_around_turns: [2, 4]
  hesitation_prob: 0.02           # turn one way and straight back
  look_pair_prob: 0.015           # look_up + look_down (or the reverse)
  detour_prob: 0.05               # per frontier choice: a random frontier instead of the best
  press_blocked_prob: 0.1         # per step facing an obstacle: press forward into it 1-max_presses times;
  max_presses: 2                  # these stay training targets (human demos bump; IL learns them too)
perturbation:                     # DART-style noise injection, then recovery by the demonstrator
  prob: 0.06                      # per step: 1-2 random turns, or a turn + 1-2 forward steps
  bump_prob: 0.3                  # per step where forward is blocked: step forward 1-max_bumps times anyway
  max_turns: 2
  max_forwards: 2
  max_bumps: 2
  overshoot_prob: 0.5             # per episode: at the stop, walk on 1-max_overshoot forward steps first,
  max_overshoot: 2                # so the demos also show stopping nearer the goal (argmax agents overshoot)
  min_step: 0                     # no perturbation before this step
  train_on_perturbations: false   # false: perturbation steps get BC weight 0 (Demo.train_mask)
