# The longer recipe: configs/quickstart.yaml's network and training (the reasons for each of
# its settings are given there) on four times the generated lots, and two closed-loop learning
# rounds of twice the roll-outs, the round that stands for the run chosen on twice the
# validation-world episodes. 58-67 minutes on a 2-core AMD EPYC; run it as a background job:
#   nohup python -m jparking.quickstart --config configs/long.yaml --workdir runs/long --no-progress > long.log 2>&1 &
# Two trainings (docs/dagger.md, "The longer recipe"): 77.5% [74.0, 80.7] of 600 held-out
# episodes (300 each on two seeds) against the quickstart's 71.8% of 900 on the same episodes
# (three trainings). With its cameras showing another lot the first parked 7.3 points [1.9, 12.7]
# less; the second parked 1.8 more [-0.6, +4.1] (450 episodes): like the quickstart, as often
# without its images.
data:
  source: synthetic
  image_size: [48, 96]
  frame_step: 2
  num_workers: 2
model:
  backbone: efficientnet-b0
  backbone_width_scale: 0.5
  backbone_depth_scale: 0.34
  bev_channels: 16
  aspp_channels: 8
  aspp_rates: [2, 4, 6]
  bev_x_bound: [-10.0, 10.0, 0.4]
  bev_y_bound: [-10.0, 10.0, 0.4]
  d_bound: [0.5, 12.5, 0.5]
  bev_encoder_size: 64
  bev_encoder_channels: [16, 32, 64]
  query_en_dim: 64
  query_en_heads: 4
  query_en_layers: 1
  query_en_ff: 128
  memory_layout: cells
  tf_de_dim: 64
  tf_de_heads: 4
  tf_de_layers: 2
  tf_de_ff: 256
  use_depth_distribution: true
  target_shape: square
train:
  epochs: 6
  batch_size: 16
  learning_rate: 1.0e-3
  val_every_epochs: 2
  log_every_steps: 10
  val_greedy_samples: 64
  depth_weight: 1.0
sim:
  render_size: [192, 108]
  expert_steer_reserve: true
  train_tasks: 240
  val_tasks: 12
  workers: 2
eval:
  episodes: 150
  workers: 1
  trajectory_pub_frequency: 2.0
  target_speed: 1.4
dagger:
  rounds: 2
  rollout_episodes: 60
  states_per_episode: 3
  # one epoch per round over an aggregate four times the quickstart's
  epochs_per_round: 1
  interpolate: 0.5
  eval_episodes: 60
