# python -m objnerf.export format=colmap|nerfstudio in_dir=D out_dir=E
defaults:
  - export_schema
  - stage_defaults
  - override hydra/job_logging: none
  - override hydra/hydra_logging: none
  - _self_

format: ???
in_dir: ???
out_dir: ???
points_per_view: 200   # 3D points sampled from each training view's depth (COLMAP points3D, nerfstudio ply)
