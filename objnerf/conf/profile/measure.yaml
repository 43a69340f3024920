# The measurements quoted in docs/train.md (the paper's Fig. 7 and 9 settings, scaled to fit 2 CPU cores):
# ideal data, 100 training views at radius 0.6, depth on and off, for each object; and 2 cm /
# 3 degree pose noise with and without extrinsics optimisation, for the cup.
name: measure
only: [baseline, pose_noise]
render:
  width: 320
  height: 240
  samples: 8
  texture_size: 1024
n_test: 10
train:
  steps: 300
  rays_per_step: 1024
  # the grid these measurements were made with; at 1024-ray steps a 64^3 grid's refreshes cost more
  # than its fewer samples save (conf/train/default.yaml)
  occupancy_resolution: 32
  occupancy_update_every_step_until: 64
  occupancy_refresh_unoccupied_share: 1.0   # every cell at every refresh, as these profiles were measured
  coarse_samples_per_diagonal: null          # every step at the fine step, as these were measured
  medium_samples_per_diagonal: null
eval:
  previews: 2
experiments:
  baseline:
    axes: {n_views: [100], depth: [true, false], radius: [0.6]}
  pose_noise:
    objects: [cup]
    axes: {sigma_t_cm: [2], sigma_r_deg: [3], n_views: [100], depth: [true], extrinsics: [false, true], radius: [0.6]}
