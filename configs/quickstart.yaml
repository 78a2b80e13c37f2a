# The main job on a laptop CPU: synthetic data -> train -> one closed-loop learning round ->
# closed-loop evaluation.
#   python -m jparking.quickstart            (writes runs/quickstart; run again to continue)
# Same architecture as the paper, every size shrunk to train in minutes on 2 cores; the world is
# rendered at 192x108 (the reference rig's cameras, rescaled) and fed to the network at 48x96.
# Measured costs that shaped it: the BEV encoders at 128x128 took ~3/4 of a training step, so
# the BEV grid is 0.4 m (50x50) encoded at 64x64, and the decoder reads the 16 fused cells as
# memory tokens (memory_layout: cells) so that it can be 64 wide.
data:
  source: synthetic
  image_size: [48, 96]
  frame_step: 2
  num_workers: 2
  # Half the training samples seen mirrored across the car's axis (docs/design.md §5): off here.
  # Measured (docs/dagger.md, "Mirrored samples and mirrored plans"), one training: 59.3% of 150
  # validation-split episodes against this file's 73.3 (same machine). To try it:
  # mirror_prob: 0.5
model:
  backbone: efficientnet-b0
  # Twice the width of the earlier 0.25 (docs/dagger.md, "A backbone twice as wide"): over three
  # trainings +3.0 points [+0.4, +5.6] on 900 paired validation-split and held-out episodes,
  # askew stops -2.4 [-4.6, -0.2], at ~74 samples/s against ~79. Neither width parks less with
  # its cameras showing another lot. The reference's full width (1.0): -2.0 [-5.5, +1.5] against 0.5.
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
  # The lift's depth distribution, supervised by the simulator's depth maps (train.depth_weight
  # below; docs/design.md §4.1): each camera feature goes where along its ray the surface it
  # shows is, instead of into every depth bin. Measured (docs/dagger.md, "Supervising the lift's
  # depth"): on 150 validation-split episodes 78.0% against 70.0% without (+8.0 [+0.6, +15.2],
  # paired), and the first policy of this file that parks clearly more often with its cameras
  # than blind (on 150 held-out episodes 79.3% sighted, 65.3% blind). That was one training:
  # three more parked 59% and barely more than blind (docs/dagger.md, "The same recipe trained
  # again").
  use_depth_distribution: true
  # The target as the reference gives it: a square around the slot's centre, no heading, so the
  # slot's heading and its neighbours can only come from the cameras. Measured (docs/dagger.md,
  # this file's recipe on 3 x 150 held-out episodes): this square parks 75.6% sighted and
  # 63.6% blind (cameras at the sky), +12.0 points [+7.5, +16.4]; jparking's option
  # `oriented` (the parked car's rectangle, heading included) parked 55-74% in the runs there,
  # but as often blind as sighted: with the heading given, the network planned from the target
  # alone. Its failures are mostly headings: ~1/5 of episodes end in the slot >10° askew (PVR).
  # `square_coverage` (the square around the point itself, not its 0.4 m cell) puts the car on
  # the point but parked less: 52.7% of 150 validation-split episodes against 70.0.
  target_shape: square
  # The auxiliary BEV segmentation head on the simulator's bev_gt maps (README); off here. Measured
  # (docs/dagger.md, 150 held-out episodes): with the oriented target it changes nothing (74.0%
  # sighted, 76.0% blind); with this square target the policy leans on its cameras harder (50.0%
  # sighted, 34.0% blind; 47.3 / 34.7 with three times the lots) but parked no better; with this
  # file's 2-Hz recipe 61.3% on the validation split against 79.3% without it; on top of this
  # file's depth supervision, five trainings on one machine parked 65.9% there on average against
  # this file's 60.0 (five trainings; +5.8 points [-2.3, +13.9] between the means), and collided
  # as often blind as sighted: not told apart. To try it:
  # bev_seg_head: true           (and train.bev_seg_weight below)
train:
  epochs: 6
  batch_size: 16
  learning_rate: 1.0e-3
  val_every_epochs: 2
  log_every_steps: 10
  val_greedy_samples: 64
  # bev_seg_weight: 1.0          (with model.bev_seg_head: true)
  # The depth loss (with model.use_depth_distribution above): cross-entropy of the lift's depth
  # bins against the true depth of each feature cell's ray, added to the token loss.
  depth_weight: 1.0
  # A moving average of the parameters (docs/design.md §5): off here. Measured (docs/dagger.md),
  # on this file's behaviour cloning with the same raw parameters: 56.7% of 150 validation-split
  # episodes against the last parameters' 62.0%. To try it:
  # ema_decay: 0.995
  # Input-token noise (docs/design.md §4.7): off here. Measured (docs/dagger.md, two training
  # seeds): σ = 3 bins cuts the greedy plans' open-loop errors by a third to a half, but on 150
  # validation-split episodes it parked 51.7% after the DAgger round (mean of the two) against
  # this recipe's 63.3%. To try it:
  # token_input_noise: 3
sim:
  render_size: [192, 108]
  # The generator's expert plans for the car with 3 degrees of steering in reserve, as the
  # closed-loop oracle and the evaluation's expert do (docs/simulator.md); without it 50 of the
  # 60 tasks turn at full lock. Measured over three trainings each (docs/dagger.md, "What a
  # network that predicted its labels would park"): on 900 paired validation-split and held-out
  # episodes +3.1 points [-0.9, +7.1], collisions -4.3 [-6.9, -1.7].
  expert_steer_reserve: true
  train_tasks: 60
  val_tasks: 6
  workers: 2
eval:
  # 50 per scene: a rate's 95% interval is about ±8 points overall, ±13 per scene. The
  # quickstart runs each episode a second time with its cameras showing another lot's drive
  # (--blind-check other-lot; its setup plans that lot's expert maneuver too). An episode
  # costs about 0.4 s of CPU to set up (lot, expert check, renderer textures) plus 0.015 s per
  # simulated second (renders, plans in batches of 8, control): 0.6-0.8 s for a 15-25 s park.
  episodes: 150
  # One process: each extra worker would compile the network again on 2 cores.
  workers: 1
  # Re-plan twice a second (the reference: once). Measured on 150 validation-split episodes
  # (docs/dagger.md, "Re-planning twice a second"): the same round-1 checkpoint parks 74.0%
  # against 63.3% at 1 Hz, and with its DAgger round rolled out at 2 Hz as well 79.3%.
  trajectory_pub_frequency: 2.0
  # Reverse at 1.4 m/s (the reference: about 1), in the evaluations and the DAgger round's
  # roll-outs alike. Measured over three trainings each (docs/dagger.md, "Driving faster, the
  # round's roll-outs too"): +6.7 points [+1.6, +11.7] on 450 validation-split episodes and
  # +8.4 [+3.4, +13.4] on 450 held-out ones, paired, mostly fewer askew stops; 0.6 m/s lost
  # 10.4 points. The expert through the same controller: 99.3% of 150 (100% at 1 m/s).
  target_speed: 1.4
  # Each plan averaged with the mirror image of the plan of the mirrored view (docs/design.md §7):
  # off here. Measured on two checkpoints (docs/dagger.md): -9.7 points [-15.4, -3.8] over 300
  # validation-split episodes, more askew stops. To try it:
  # mirror_average: true
  # Beam search instead of greedy decoding (docs/design.md §4.8): off here. Measured on two
  # checkpoints (docs/dagger.md, "Beam search instead of greedy decoding"), 4 beams: -39.3
  # points [-45.1, -33.1] over 300 validation-split episodes. To try it:
  # beam_width: 4
dagger:
  # One DAgger round after the behaviour-cloning run (docs/dagger.md): 30 roll-outs on
  # training-split worlds, up to 3 oracle-labelled states each, 2 epochs over the aggregate at
  # half the learning rate. Measured on 150 validation-split episodes (docs/dagger.md, at 2 Hz):
  # 63.3% -> 79.3% (an earlier 1-Hz recipe on held-out episodes: one run 63.3% -> 74.0%, another
  # 60.7% -> 55.3%). The quickstart evaluates the round with the best PSR on the validation
  # worlds (dagger.eval_episodes; `choose: last` would take the last round instead,
  # docs/dagger.md "Which round stands for the run"). rounds: 0 is the plain run. A second round from the
  # interpolated first (docs/dagger.md, 10-13 minutes more on 2 cores) moved the validation
  # split by +13.3, -2.7 and -14.0 points in three training runs: not taken. To try it: rounds: 2
  # Two rounds of 60 roll-outs and one epoch each (configs/long.yaml's) on these 60 lots: the second
  # lowered the validation worlds in three trainings of three, and the runs parked as this file's
  # (+0.0 points [-3.4, +3.4], 450 paired; docs/dagger.md "The longer recipe's rounds on the
  # quickstart's 60 lots").
  rounds: 1
  # The round stands as the average of its fine-tuned weights and its start's (docs/dagger.md,
  # "Interpolating a round with its start"): one round moved a policy by -19 to +31 points on
  # the validation split across runs, and 30 validation worlds chose the worse checkpoint in two
  # of the last two runs; the interpolation parked within 3 points of the better end in both,
  # 9-13 points above what the choice had evaluated.
  interpolate: 0.5
