# The longer recipe: the quickstart's network as it was when this was measured (backbone width
# 0.25, no depth supervision; configs/quickstart.yaml has moved on since) on four times the
# generated lots, and two closed-loop learning rounds of twice the roll-outs, chosen on twice
# the validation-world episodes. 74 minutes on a 2-core AMD EPYC; run it as a background job:
#   nohup python -m jparking.quickstart --config configs/long.yaml --workdir runs/long --no-progress > long.log 2>&1 &
# It parked 66.7% [58.8, 73.7] of 150 held-out episodes (docs/dagger.md, "The longer recipe").
data:
  source: synthetic
  image_size: [48, 96]
  frame_step: 2
  num_workers: 2
model:
  backbone: efficientnet-b0
  backbone_width_scale: 0.25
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
  target_shape: square
train:
  epochs: 6
  batch_size: 16
  learning_rate: 1.0e-3
  val_every_epochs: 2
  log_every_steps: 10
  val_greedy_samples: 64
sim:
  render_size: [192, 108]
  train_tasks: 240
  val_tasks: 12
  workers: 2
eval:
  episodes: 150
  workers: 1
dagger:
  rounds: 2
  rollout_episodes: 60
  states_per_episode: 3
  # one epoch per round over an aggregate that grows by ~6000 samples a round
  epochs_per_round: 1
  eval_episodes: 60
