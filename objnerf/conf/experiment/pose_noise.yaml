# Paper Fig. 9: the baseline with noisy poses, translation and rotation separately, with and
# without joint extrinsics optimisation; evaluated on the training views (poses drift).
name: pose_noise
scene: single
cameras: hemisphere
objects: [cup, laptop, book, bluebell]
poses: [noise]
masks: [ideal]
eval_split: train
axes:
  sigma_t_cm: [0, 0.5, 1, 2, 4, 8]    # with sigma_r_deg = 0
  sigma_r_deg: [0, 1, 2, 3, 5, 8]     # with sigma_t_cm = 0
  n_views: [100]
  depth: [true, false]
  extrinsics: [false, true]
  radius: [0.6, 1.1]    # the paper repeats the baseline with mask and pose noise at both distances
  seed: [0]
