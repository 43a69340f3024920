# The full local study (`snakemake --cores all reproduce_all --config profile=study`): every
# experiment, the mask-robust one included, all four objects, both methods where the paper has the
# experiment (Table II, Figs. 7 and 8), at 320x240, sized to run alone on a 2-core machine in about
# an hour (1 h 7 min measured: docs/workflow.md). Left out to fit that: 50 and 200 views in Fig. 7
# (10, 25, 100 remain), mask IoUs 0.9 and 0.8 in Fig. 8 (1.0, 0.85, 0.7 remain); profile=paper has
# them all, with the paper's sizes.
# Sizes by measurement (docs/workflow.md, "Choosing the profiles' sizes"): the small field at 1200
# steps of 1024 rays is past the knee of the quality-against-time curve (benchmarks/step_budget.py).
name: study
render:
  width: 320
  height: 240
  samples: 8
  texture_size: 1024
n_test: 10
train:
  steps: 1200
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
  previews: 2
  max_views: 10       # the pose-noise runs score their training views: ten of them
  mesh: {resolution: 160, samples: 30000}
experiments:
  baseline:
    axes: {n_views: [10, 25, 100], depth: [true, false], radius: [0.6, 1.1]}
  instance_noise:
    axes: {target_iou: [1.0, 0.85, 0.7], n_views: [25, 100], depth: [true, false], radius: [0.6]}
  pose_noise:
    axes: {sigma_t_cm: [0, 2, 4], sigma_r_deg: [0, 3, 6], n_views: [100], depth: [true, false],
           extrinsics: [false, true], radius: [0.6]}
  constrained:
    axes: {n_views: [100], depth: [true, false], robust: [false, true]}
  mask_robust:
    axes: {target_iou: [1.0, 0.85, 0.7], n_views: [100], depth: [true, false], radius: [0.6], robust: [false, true]}
