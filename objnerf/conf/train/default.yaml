# Training: what each key does, in a line or two. Where a default was chosen by measurement,
# docs/train.md ("Defaults chosen by measurement") gives the figures. "ours" marks what the paper
# does not have; 0 / null / false there is the paper.
defaults: [default_schema, _self_]
steps: 2000              # the paper
rays_per_step: 4096      # Instant-NGP's first batch (1 << 12); every step's batch when samples_per_step is null
# Instant-NGP's batching: each step draws as many rays as carried about this many field samples
# in the step before (its testbed: 1 << 18). null: every step draws rays_per_step rays.
samples_per_step: null
max_rays_per_step: 262144   # Instant-NGP: the adaptive batch never exceeds 1 << 18 rays
# ours: a fraction f of each batch from the positive rays, importance-weighted so that the expected
# loss stays the paper's (losses.stratified_ray_weights). null: a uniform draw (the paper).
positive_fraction: null
n_views: null            # null: every training view; N: the first N
# ours (losses.robust_ray_weights): after a warm-up, rays whose mask label the field disputes leave
# the loss. false: the paper.
robust_masks: false
robust:
  method: agreement      # agreement: by the field's opacity; trimmed: RobustNeRF's, the worst rays of each batch leave
  warmup_fraction: 0.2   # of train.steps before any ray is ignored
  empty_opacity: 0.1     # agreement: a positive ray rendered below this opacity is ignored
  solid_opacity: 0.3     # agreement: a negative ray rendered above this opacity is ignored (measured: docs/train.md)
  inlier_quantile: 0.9   # trimmed: the share of each batch's rays kept, those with the smallest loss
depth: true
# the colour term: norm, the paper's ||e_rgb||_2 per ray as written; huber, Instant-NGP's loss
# (configs/nerf/base.json), a Huber loss of delta 0.1 per colour channel, over 5 (docs/train.md)
rgb_loss: norm
depth_weight: 3.0        # the paper's w_depth
depth_max_transmittance: 1.0e-4   # the paper: the depth term sees rays with T_N below this
surface_colour_weight: 0.3    # ours: keeps dark objects from a black fog (docs/train.md); 0 = the paper's loss (train=paper)
positive_opacity_weight: 0.1  # ours: -log O on positive rays keeps thin parts alive (docs/design.md); 0 = the paper's loss
optimize_extrinsics: false
lr: 0.01                 # Instant-NGP
lr_end_fraction: 0.1     # ours: the field's learning rate decays exponentially to this fraction of lr
# ours, off (1 and 0): the field's rate starts at lr_start_factor x the schedule's and falls to it
# by step lr_start_steps (faster on ideal poses, worse with optimize_extrinsics: docs/train.md).
lr_start_factor: 1.0
lr_start_steps: 0
adam_betas: [0.9, 0.99]  # Instant-NGP
adam_eps: 1.0e-15        # Instant-NGP
extrinsics_lr_start: 3.3e-4   # the paper, decayed exponentially ...
extrinsics_lr_end: 1.0e-5     # ... to this
extrinsics_adam_betas: [0.9, 0.99]   # the paper
extrinsics_adam_eps: 1.0e-9          # the paper
samples_per_diagonal: 512     # ray-marching step: the loose box's diagonal / this
# ours: the first coarse_march_steps steps march at most coarse_samples_per_diagonal samples per
# diagonal, then until medium_march_steps at most medium_samples_per_diagonal (docs/train.md).
# null: that phase at samples_per_diagonal. Never finer than samples_per_diagonal.
coarse_samples_per_diagonal: 128
coarse_march_steps: 128
medium_samples_per_diagonal: 256
medium_march_steps: 1000
early_stop_transmittance: 1.0e-4   # samples behind this transmittance are dropped (0: keep all)
occupancy_resolution: 64      # cells per side of the occupancy grid over the loose box (measured: docs/train.md)
occupancy_update_every: 16    # Instant-NGP
# ours: the grid is also updated after each of the first steps, so that cells pruned too early
# can come back while the field changes fast (docs/train.md).
occupancy_update_every_step_until: 16
# ours, after Instant-NGP: from this step on, a refresh evaluates every occupied cell and
# occupancy_refresh_unoccupied_share of the others; the rest only decay (docs/train.md).
# 1: every refresh evaluates every cell.
occupancy_refresh_all_until: 256
occupancy_refresh_unoccupied_share: 0.25
occupancy_decay: 0.95         # Instant-NGP: each update decays a cell's density estimate by this
occupancy_threshold: 0.01     # Instant-NGP: a cell is occupied while its opacity over one step exceeds this
mlp_width: 64            # Instant-NGP: hidden width of the density and colour MLPs
# the unit the raw density exp(out[0]) is in: metre (ours: sigma per metre), or box (Instant-NGP's:
# per unit of the field's box, here the loose box's mean side; the paper's method trains dark
# objects into a black fog without it: docs/train.md)
density_unit: metre
checkpoint_every: 500    # steps between checkpoints (each ~0.3 s and 200 MB at the default field)
device: auto             # auto: cuda when available, else cpu
# auto: the fused CPU kernels (hash encoding, marcher, compositing, float32 MLPs) where they build;
# fused: the same, required; reference: plain float32 PyTorch throughout.
kernels: auto
threads: 0               # CPU threads for torch and the fused kernels; 0 = every core (the workflow passes its job's threads)
field:
  levels: 16             # the paper's Table I
  log2_table_size: 19
  features_per_level: 2
  base_resolution: 16
  finest_resolution: 2048
