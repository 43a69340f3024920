# Paper Fig. 7: ideal data, well-distributed views, by number of views, depth and distance.
name: baseline
scene: single
cameras: hemisphere
objects: [cup, laptop, book, bluebell]
poses: [ideal]
masks: [ideal]
eval_split: test
axes:
  n_views: [10, 25, 50, 100, 200]
  depth: [true, false]
  radius: [0.6, 1.1]
  seed: [0]
  method: [paper, ours]   # the paper's method and ours, side by side (objnerf/workflow.py, METHODS)
