# The paper's study: the full axes of objnerf/conf/experiment/*.yaml at 640x480 and 2000 steps,
# trained with the default loss (two terms of ours beside the paper's: docs/train.md).
name: paper
render:
  width: 640
  height: 480
  samples: 16
  texture_size: 1024
n_test: 50
train:
  steps: 2000
eval:
  previews: 3
experiments: {}
