# For the test suite: the smallest DAG that still passes through every stage and rule.
name: tiny
render:
  width: 64
  height: 48
  samples: 1
  texture_size: 128
n_test: 2
train:
  steps: 30
  rays_per_step: 256
  samples_per_diagonal: 96
  # the grid measured for these sizes (the default's 64^3 grid and 16-step warm-up are sized for
  # 4096-ray steps; conf/train/default.yaml)
  occupancy_resolution: 16
  occupancy_update_every_step_until: 64
  occupancy_refresh_unoccupied_share: 1.0   # every cell at every refresh, as these profiles were measured
  checkpoint_every: 10
  field:
    levels: 6
    log2_table_size: 12
    finest_resolution: 128
eval:
  previews: 1
  mesh: {resolution: 32, samples: 2000}
experiments:
  baseline:
    objects: [cup]
    axes: {n_views: [4], depth: [true], radius: [0.6]}
  instance_noise:
    objects: [cup]
    axes: {target_iou: [0.8], n_views: [4], depth: [true], radius: [0.6]}
  pose_noise:
    objects: [cup]
    axes: {sigma_t_cm: [2], sigma_r_deg: [], n_views: [4], depth: [true], extrinsics: [true], radius: [0.6]}
  constrained:
    objects: [laptop]   # the largest object: still visible in 64 x 48 thumbnails
    poses: [ideal]
    masks: [segmenter]
    axes: {n_views: [4], depth: [true], robust: [false]}
  mask_robust:
    objects: [cup]
    axes: {target_iou: [0.8], n_views: [4], depth: [true], radius: [0.6], robust: [true]}
