# python -m objnerf.report step=aggregate|figures study=smoke results=results
# (study: the workflow profile; `profile` is taken by the conf/profile group)
defaults:
  - report_schema
  - stage_defaults
  - override hydra/job_logging: none
  - override hydra/hydra_logging: none
  - _self_

step: ???
study: smoke
results: results
allow_mixed: false   # true: pool runs of different commits or compute records in one report
