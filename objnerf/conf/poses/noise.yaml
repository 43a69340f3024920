defaults: [noise_schema, _self_]
sigma_t: 0.02      # metres
sigma_r_deg: 3.0   # degrees
