# The default workflow profile (`make reproduce`): every figure a curve (at least three values
# on each swept axis, with and without depth) and all eight cells of Table II over the four
# objects, sized for about 20 minutes on a 2-core machine from an empty results/. The curves use
# one or two objects; the full local study is profile=study. Sizes by measurement (docs/workflow.md,
# "Choosing the profiles' sizes"): 320x240 renders (structure from motion needs them), the small
# field at 800 steps of 1024 rays, at the knee of the quality-against-time curve.
name: smoke
render:
  width: 320
  height: 240
  samples: 4
  texture_size: 1024
n_test: 5
train:
  steps: 800
  rays_per_step: 1024
  samples_per_diagonal: 128
  # the grid measured for these sizes (the default's 64^3 grid and 16-step warm-up are sized for
  # 4096-ray steps; conf/train/default.yaml)
  occupancy_resolution: 16
  occupancy_update_every_step_until: 64
  occupancy_refresh_unoccupied_share: 1.0   # every cell at every refresh, as these profiles were measured
  checkpoint_every: 400
  field:
    levels: 8
    log2_table_size: 14
    finest_resolution: 256
eval:
  previews: 1
  max_views: 5        # the pose-noise runs score their training views: five of them
  mesh: {resolution: 96, samples: 5000}
experiments:
  baseline:
    objects: [cup, bluebell]
    axes: {n_views: [10, 25, 50], depth: [true, false], radius: [0.6, 1.1]}
  instance_noise:
    objects: [cup, bluebell]
    axes: {target_iou: [1.0, 0.85, 0.7], n_views: [50], depth: [true, false], radius: [0.6]}
  pose_noise:
    objects: [cup]
    axes: {sigma_t_cm: [0, 2, 4], sigma_r_deg: [0, 3, 6], n_views: [50], depth: [true, false],
           extrinsics: [false, true], radius: [0.6]}
  constrained:
    axes: {n_views: [50], depth: [true, false], robust: [false]}
  mask_robust:
    objects: [cup]
    axes: {target_iou: [1.0, 0.85, 0.7], n_views: [50], depth: [true, false], radius: [0.6], robust: [false, true]}
