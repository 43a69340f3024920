defaults: [sfm_schema, _self_]
features: sift           # sift | orb
matcher: auto            # auto: sequential for the constrained path, exhaustive otherwise
max_features: 4096
sequential_overlap: 10
threads: 0
