defaults: [segmenter_schema, _self_]
method: grabcut
iterations: 5
use_depth: false
