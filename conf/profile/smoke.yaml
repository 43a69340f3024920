# The default workflow profile: every experiment with reduced axes, image size and steps, so
# the whole DAG runs from an empty results/ in minutes on 2 cores. Values here are merged over
# conf/experiment/*.yaml (axes) and the stage configs (render, train).
name: smoke
render:
  width: 96
  height: 72
  samples: 2
  texture_size: 256
n_test: 3
train:
  steps: 300
  rays_per_step: 1024
  samples_per_diagonal: 128
  occupancy_resolution: 16
  checkpoint_every: 100
  field:
    levels: 8
    log2_table_size: 14
    finest_resolution: 256
eval:
  previews: 1
  mesh: {resolution: 64, samples: 10000}
experiments:
  baseline:
    objects: [cup]
    axes: {n_views: [8], depth: [true, false], radius: [0.6, 1.1]}
  instance_noise:
    objects: [laptop]  # the cup is under the noise generator's 200 visible pixels in thumbnails
    axes: {target_iou: [1.0, 0.8], n_views: [8], depth: [true, false], radius: [0.6]}
  pose_noise:
    objects: [cup]
    axes: {sigma_t_cm: [2], sigma_r_deg: [3], n_views: [8], depth: [true], extrinsics: [false, true], radius: [0.6]}
  constrained:
    objects: [cup, laptop]
    # structure-from-motion needs more than thumbnails: the diorama is rendered larger
    render: {width: 320, height: 240, samples: 4, texture_size: 1024}
    axes: {n_views: [30], depth: [true], robust: [false]}
  mask_robust:
    objects: [laptop]
    axes: {target_iou: [0.8], n_views: [8], depth: [true], radius: [0.6], robust: [false, true]}
