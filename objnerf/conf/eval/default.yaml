defaults: [default_schema, _self_]
split: test      # test: novel views; train: the training views at the final poses (pose experiment)
# test views are rendered at: estimated, their transform_matrix (what poses=sfm registered them
# at, as a SLAM system localises every frame; the truth for every other pose source); ground_truth, their
# gt_transform_matrix (then a residual misalignment of the SfM frame counts as an object error)
test_poses: estimated
# true: where a frame has gt_amodal, score each object against its full silhouette and depth as
# if the others were absent (its NeRF renders it whole); false: against the visible instance map
# (what a hidden part of the object then counts as: a false positive)
amodal: true
# where a frame has no amodal truth for the object: leave_out, the pixels where another object may
# hide it (the masked region R_m, by training's rule) are scored by no metric; score: they count,
# as the visible mask says (a hidden part the NeRF renders is then a false positive)
occluded: leave_out
max_views: null  # null: every view of the split
previews: 3      # views with preview PNGs
opacity_threshold: 0.5   # the paper: a pixel is object where the rendered opacity exceeds this
# R/mesh.ply and its surface metrics (objnerf/evaluation/extract.py, objnerf/evaluation/surface.py)
mesh:
  resolution: 256          # marching-cubes cells along the loose box's longest side
  level_opacity: 0.5       # the surface: where one marching step of the field would have this opacity
  outer_only: true         # false: the raw level set, iso-surfaces inside the object included
  closing_opacity: 0.005   # the outside: what the box's boundary reaches through density below this level
  skirt_steps: 3           # the inside starts this many marching steps from the outside (the soft edge is kept)
  max_faces: 100000        # quadric decimation to at most this many faces (null: keep every face)
  samples: 50000           # points sampled on each surface for the metrics (Monte Carlo error far below 0.01 cm)
  visibility_tolerance_m: 0.005   # a true surface point counts as seen where a training view's depth is within this of it
