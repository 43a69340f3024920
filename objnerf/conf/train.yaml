# python -m objnerf.train data=E object=cup out_dir=R train.steps=2000 train.depth=true ...
defaults:
  - train_schema
  - stage_defaults
  - train: default
  - eval: default
  - override hydra/job_logging: none
  - override hydra/hydra_logging: none
  - _self_

data: ???
object: ???
out_dir: ???
seed: 0
