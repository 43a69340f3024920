defaults: [segmenter_schema, _self_]
method: grabcut
iterations: 5
use_depth: true      # sure background from depth: outside the loose box, or on the table plane
