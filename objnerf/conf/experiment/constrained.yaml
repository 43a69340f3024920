# Paper Table II: the diorama from a constrained trajectory; masks ideal or from a segmenter,
# poses ideal or from structure-from-motion, depth on or off; mean +- std over the objects.
name: constrained
scene: diorama
cameras: constrained
objects: [laptop, book, cup, bluebell]
poses: [ideal, sfm]
masks: [ideal, segmenter]
eval_split: test
# The robot's camera: its colour images go through a real RGB camera's imperfections (motion blur,
# exposure error, vignetting, noise; conf/render/default.yaml, render.sensor).
render: {realistic: true}
axes:
  n_views: [100]
  depth: [true, false]
  seed: [0]
  robust: [false, true]   # ours: Table II's rows again with the mask-robust training mode
  method: [paper, ours]   # the paper's method and ours, side by side (objnerf/workflow.py, METHODS)
