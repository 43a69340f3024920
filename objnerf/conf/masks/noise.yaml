defaults: [noise_schema, _self_]
target_iou: 0.8
tolerance: 0.01     # the paper: "within 1% of the desired value"
min_pixels: 200     # objects with fewer visible pixels are left as they are
