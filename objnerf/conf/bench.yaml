# python -m objnerf.bench out=FILE.json
defaults:
  - bench_schema
  - stage_defaults
  - override hydra/job_logging: none
  - override hydra/hydra_logging: none
  - _self_

out: ???
quick: false         # true: fewer repeats, no time-to-quality
ttq_width: 320       # time-to-quality dataset: cup, radius 0.6, 100 training views at this size
ttq_height: 240
budget_s: 180        # give up on time-to-quality after this much training
check_every_s: 0.5   # evaluate on the test views every this many seconds of training (not counted as training): the figure's resolution
