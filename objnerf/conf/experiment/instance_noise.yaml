# Paper Fig. 8: the baseline with noisy instance masks of a controlled IoU.
name: instance_noise
scene: single
cameras: hemisphere
objects: [cup, laptop, book, bluebell]
poses: [ideal]
masks: [noise]
eval_split: test
axes:
  target_iou: [1.0, 0.95, 0.9, 0.85, 0.8, 0.75, 0.7]
  n_views: [25, 50, 100]
  depth: [true, false]
  radius: [0.6, 1.1]    # the paper repeats the baseline with mask and pose noise at both distances
  seed: [0]
  method: [paper, ours]   # the paper's method and ours, side by side (objnerf/workflow.py, METHODS)
