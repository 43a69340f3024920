# python -m objnerf.bench out=FILE.json
defaults:
  - bench_schema
  - stage_defaults
  - override hydra/job_logging: none
  - override hydra/hydra_logging: none
  - _self_

out: ???
quick: false
