defaults: [default_schema, _self_]
steps: 2000              # the paper
rays_per_step: 4096
n_views: null            # null: every training view; N: the first N
depth: true
depth_weight: 3.0        # the paper's w_depth
optimize_extrinsics: false
lr: 0.01                 # Instant-NGP
extrinsics_lr_start: 3.3e-4   # the paper, decayed exponentially ...
extrinsics_lr_end: 1.0e-5     # ... to this
samples_per_diagonal: 512     # ray-marching step: the loose box's diagonal / this
occupancy_resolution: 32      # cells per side of the occupancy grid over the loose box
checkpoint_every: 250
device: auto             # auto: cuda when available, else cpu
kernels: auto            # auto = the fused CPU kernels (hash encoding, ray marcher) where they build, MLPs in bfloat16 where the CPU has AMX; fused = the same, the kernels required; reference = plain float32 PyTorch
field:
  levels: 16             # the paper's Table I
  log2_table_size: 19
  features_per_level: 2
  base_resolution: 16
  finest_resolution: 2048
