defaults: [default_schema, _self_]
steps: 2000              # the paper
rays_per_step: 4096      # Instant-NGP's first batch (1 << 12); the batch of every step when samples_per_step is null
# Instant-NGP's batching: each step draws as many rays as carried about this many field samples
# (after early termination) in the step before. Instant-NGP's testbed uses 1 << 18 = 262144.
# null: every step draws rays_per_step rays.
samples_per_step: null
max_rays_per_step: 262144   # Instant-NGP: the adaptive batch never exceeds 1 << 18 rays
# null: each batch is a uniform draw from the pool of positive and negative rays (the paper).
# f: ours, a fraction f of each batch from the positive rays, importance-weighted so that the
# expected loss stays the paper's (objnerf/train/losses.py, stratified_ray_weights).
positive_fraction: null
n_views: null            # null: every training view; N: the first N
# ours (objnerf/train/losses.py, robust_ray_weights): after a warm-up, a ray whose mask label the
# field disputes leaves the loss (a positive ray it renders nearly empty, a negative one it
# renders partly solid), as vMAP ignores its "unknown" band. false: the paper.
robust_masks: false
robust:
  method: agreement      # agreement: by the field's opacity (above); trimmed: RobustNeRF's, the worst rays of each batch leave
  warmup_fraction: 0.2   # of train.steps before any ray is ignored: the field first learns what most views agree on
  empty_opacity: 0.1     # agreement: a positive ray rendered below this opacity is ignored
  solid_opacity: 0.3     # agreement: a negative ray rendered above this opacity is ignored (chosen by measurement: README, "Mask-robust training")
  inlier_quantile: 0.9   # trimmed: the share of each batch's rays kept, those with the smallest loss
depth: true
depth_weight: 3.0        # the paper's w_depth
depth_max_transmittance: 1.0e-4   # the paper: the depth term sees rays with T_N below this
surface_colour_weight: 0.3    # ours (objnerf/train/losses.py): keeps dark objects from a black fog; 0 = the paper's loss (train=paper)
positive_opacity_weight: 0.1  # ours (objnerf/train/losses.py): -log O on positive rays keeps thin parts from dying out; 0 = the paper's loss (train=paper)
optimize_extrinsics: false
lr: 0.01                 # Instant-NGP
lr_end_fraction: 0.1     # ours: the field's learning rate decays exponentially to this fraction of lr
# ours, off by default (1 and 0): the field's rate starts at lr_start_factor x the schedule's
# and falls exponentially to it by step lr_start_steps. At 4 and 200 the bench's cup reaches its
# quality in half the steps, but with noisy poses and optimize_extrinsics the field fits the
# wrong poses before they move (IoU 82.6 against 93.0 %); docs/performance.md, twelfth round.
lr_start_factor: 1.0
lr_start_steps: 0
adam_betas: [0.9, 0.99]  # Instant-NGP
adam_eps: 1.0e-15        # Instant-NGP
extrinsics_lr_start: 3.3e-4   # the paper, decayed exponentially ...
extrinsics_lr_end: 1.0e-5     # ... to this
extrinsics_adam_betas: [0.9, 0.99]   # the paper
extrinsics_adam_eps: 1.0e-9          # the paper
samples_per_diagonal: 512     # ray-marching step: the loose box's diagonal / this
# ours: the first coarse_march_steps steps march at most coarse_samples_per_diagonal samples
# per diagonal (4 times the step here). A young field has little detail yet and marks about half the grid's
# cells, so those steps carry most of the samples; at the coarser step the bench's cup reaches its
# quality at about the same step in under half the time (docs/performance.md, thirteenth round).
# Then, until step medium_march_steps, at most medium_samples_per_diagonal (twice the step): the
# schedule's steps up to 1000 carry about 70 % of its samples, and the cup ends as good with 18 %
# less training (docs/performance.md, fourteenth round).
# null: that phase at samples_per_diagonal. Never finer: the profiles' 96 and 128 are left as they are.
coarse_samples_per_diagonal: 128
coarse_march_steps: 128
medium_samples_per_diagonal: 256
medium_march_steps: 1000
early_stop_transmittance: 1.0e-4   # samples behind this transmittance are dropped (0: keep all)
# cells per side of the occupancy grid over the loose box. 64 (was 32): 17 % fewer samples a step
# and better depth at the paper's 2000 x 4096 rays (the bench's cup: 164.5 against 175.3 s, depth
# MAE 0.114 against 0.129 cm; the bluebell: IoU 94.1 against 93.5 %; docs/performance.md, sixth
# round). Smaller batches pay more for its refreshes (8x the cells): the profiles set their own.
occupancy_resolution: 64
occupancy_update_every: 16    # Instant-NGP
# ours: also after each of the first steps. Before its first update a step marches every cell
# (~10x the samples), and while the field changes fast, frequent updates let cells pruned too
# early come back: the bluebell's stems (300 steps x 1024 rays, before positive_opacity_weight)
# reached IoU 0.52 with 64 such steps against 0.33 with updates at steps 2, 4, 8 and every 16,
# and 0.43 with a 200-step warm-up. 16 at 4096-ray steps (each a 64^3 refresh of 262 k points;
# the same rays as 64 steps of 1024): the bluebell kept its stems (above).
occupancy_update_every_step_until: 16
# ours, after Instant-NGP (which from step 256 evaluates a quarter of the cells drawn uniformly
# and a quarter drawn among the occupied): from step occupancy_refresh_all_until on, a refresh
# evaluates every occupied cell and this share of the others, drawn at random; the rest only
# decay. On the bench's cup: 2000 steps of 4096 rays 4.5 % faster (414.9 against 434.4 s on a
# 2-core Skylake-SP), depth MAE 0.112 against 0.117 cm, IoU 99.16 against 99.18 %; the
# bluebell 8 % faster, its IoU within seed noise (docs/performance.md, tenth round). From the
# first refresh on, partial refreshes lost a stretch of the cup's wall (0.594 cm, fifth round):
# the field must have its shape first.
# 1: every refresh evaluates every cell (the profiles' small grids: nothing to save).
occupancy_refresh_all_until: 256
occupancy_refresh_unoccupied_share: 0.25
occupancy_decay: 0.95         # Instant-NGP: each update decays a cell's density estimate by this
occupancy_threshold: 0.01     # Instant-NGP: a cell is occupied while its opacity over one step exceeds this
mlp_width: 64            # Instant-NGP: hidden width of the density and colour MLPs
checkpoint_every: 500      # steps between checkpoints (each ~0.3 s and 200 MB at the default field: 3 in a 2000-step run)
device: auto             # auto: cuda when available, else cpu
kernels: auto            # auto = the fused CPU kernels (hash encoding, ray marcher) where they build, MLPs in bfloat16 where the CPU has AMX, else in float32 through the fused AVX-512 kernel; fused = the same, the kernels required; reference = plain float32 PyTorch
threads: 0               # CPU threads for torch and the fused kernels; 0 = every core (the workflow passes its job's threads)
field:
  levels: 16             # the paper's Table I
  log2_table_size: 19
  features_per_level: 2
  base_resolution: 16
  finest_resolution: 2048
