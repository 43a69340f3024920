# Ours, beyond the paper: the mask-robust training mode (train.robust_masks) against the paper's
# training on Fig. 8's noisy masks. Its ideal-mask runs (IoU 1.0) measure what the mode costs
# where the masks are right. Table II's segmenter rows with the mode: the constrained
# experiment's robust axis.
name: mask_robust
scene: single
cameras: hemisphere
objects: [cup, laptop, book, bluebell]
poses: [ideal]
masks: [noise]
eval_split: test
axes:
  target_iou: [1.0, 0.9, 0.8, 0.7]
  n_views: [100]
  depth: [true, false]
  radius: [0.6]
  robust: [false, true]
