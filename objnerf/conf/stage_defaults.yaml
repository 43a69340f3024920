# @package _global_
# Shared by every stage app: no Hydra output folders or log files in the working directory
# (a stage's outputs are exactly its out_dir); multirun sweeps keep their small logs here.
hydra:
  output_subdir: null
  run:
    dir: .
  sweep:
    dir: multirun/${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${hydra.job.num}
  job:
    chdir: false
