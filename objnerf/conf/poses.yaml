# python -m objnerf.poses in_dir=D out_dir=E poses=ideal|noise|sfm seed=0
defaults:
  - poses_schema
  - stage_defaults
  - poses: ideal
  - override hydra/job_logging: none
  - override hydra/hydra_logging: none
  - _self_

in_dir: ???
out_dir: ???
seed: 0
