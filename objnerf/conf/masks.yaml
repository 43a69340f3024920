# python -m objnerf.masks in_dir=D out_dir=E masks=ideal|noise|segmenter|files seed=0
defaults:
  - masks_schema
  - stage_defaults
  - masks: ideal
  - override hydra/job_logging: none
  - override hydra/hydra_logging: none
  - _self_

in_dir: ???
out_dir: ???
seed: 0
