# The paper's study: the full axes of objnerf/conf/experiment/*.yaml at 640x480 and 2000 steps,
# trained with the paper's method only (objnerf/conf/train/paper.yaml: nothing of ours).
name: paper
methods: [paper]
only: [baseline, instance_noise, pose_noise, constrained]   # the paper's experiments (mask_robust is ours)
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
