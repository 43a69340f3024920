defaults: [default_schema, _self_]
split: test      # test: novel views; train: the training views at the final poses (pose experiment)
max_views: null  # null: every view of the split
previews: 3      # views with preview PNGs
opacity_threshold: 0.5   # the paper: a pixel is object where the rendered opacity exceeds this
