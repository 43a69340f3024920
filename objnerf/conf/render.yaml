# python -m objnerf.render out_dir=D scene=single scene.object=cup cameras=hemisphere ...
defaults:
  - render_schema
  - stage_defaults
  - scene: single
  - cameras: hemisphere
  - render: default
  - override hydra/job_logging: none
  - override hydra/hydra_logging: none
  - _self_

out_dir: ???
seed: 0
